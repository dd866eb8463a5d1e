"""Did the evaluated policy reach the target's lane? (``forcediff.analysis.target_alignment``)

    python experiments/target_alignment.py outputs/eval/wrench_tactile [--json OUT.json]

DIR is one policy's evaluation folder (``DIR/episodes/*.npz`` and ``DIR/evaluation.json``, as
``eval.py`` writes them); the scenes are rebuilt in the env stored with the evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from hydra.utils import instantiate

    from forcediff.analysis.records import read_records
    from forcediff.analysis.target_alignment import (
        alignment_markdown,
        alignment_summary,
        alignment_table,
        rows_as_dicts,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("--json", type=Path, default=None, help="also write rows and summary here")
    a = ap.parse_args(argv)
    records = read_records(a.eval_dir)
    if not records:
        raise SystemExit(f"{a.eval_dir}: no episodes/*.npz records")
    ev = a.eval_dir / "evaluation.json"
    if not ev.is_file():
        raise SystemExit(f"{ev} missing: the env of the evaluation is unknown")
    env_spec = dict(json.loads(ev.read_text())["config"]["env"])
    env_spec["camera"] = False
    env = instantiate(env_spec)
    rows = alignment_table(records, env)
    summary = alignment_summary(rows)
    print(alignment_markdown(rows, summary))
    if a.json:
        a.json.write_text(json.dumps({"rows": rows_as_dicts(rows), "summary": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
