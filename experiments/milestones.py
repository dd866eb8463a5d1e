"""How far did the evaluated episodes get? (``forcediff.analysis.milestones``)

    python experiments/milestones.py outputs/eval/wrench_tactile [MORE_DIRS ...] [--json OUT.json]

Each DIR is one policy's evaluation folder (``DIR/episodes/*.npz``, as ``eval.py`` writes it).
Prints, per folder, how many episodes sealed the cup on something, held the target, carried it
out of the shelf, held it at home, and succeeded.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from forcediff.analysis.milestones import milestone_counts, milestone_markdown
    from forcediff.analysis.records import read_records

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dirs", type=Path, nargs="+")
    ap.add_argument("--json", type=Path, default=None, help="also write the counts here")
    a = ap.parse_args(argv)
    counts = {}
    for d in a.eval_dirs:
        records = read_records(d)
        if not records:
            raise SystemExit(f"{d}: no episodes/*.npz records")
        counts[str(d)] = milestone_counts(records)
    print(milestone_markdown(counts))
    if a.json is not None:
        a.json.write_text(json.dumps(counts, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
