"""Do two evaluations of the same scenes end the same way? Per-scene outcomes side by side.

    python experiments/benchmarks/outcome_agreement.py EVAL_A EVAL_B [--names fp32 int8]

``EVAL_A`` and ``EVAL_B`` are evaluation folders (``eval.py ... out=DIR``: ``DIR/episodes/``)
of the same policy run two ways, e.g. fp32 against ``inference_dtype=int8`` or against the
int8 export. Prints a table of the scenes both recorded (outcome, success time, peak net force)
and the agreement rate; exits 1 when a folder has no records or they share no scene.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from forcediff.analysis.records import read_records


def agreement(a_dir: Path, b_dir: Path) -> tuple[list[tuple], int]:
    """Rows (scene, outcome A, outcome B, peak net force A, B in N) of the scenes both folders
    recorded, and how many of them end with the same outcome."""
    a = {r.index: r for r in read_records(a_dir)}
    b = {r.index: r for r in read_records(b_dir)}
    rows = [(i, a[i].outcome, b[i].outcome, float(np.max(a[i].f_net)), float(np.max(b[i].f_net)))
            for i in sorted(set(a) & set(b))]
    return rows, sum(r[1] == r[2] for r in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--names", nargs=2, default=["A", "B"])
    args = ap.parse_args(argv)
    try:
        rows, same = agreement(args.a, args.b)
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 1
    if not rows:
        print(f"{args.a} and {args.b} share no recorded scene", file=sys.stderr)
        return 1
    na, nb = args.names
    print(f"| scene | {na} | {nb} | peak F_net {na} (N) | peak F_net {nb} (N) |")
    print("|---|---|---|---|---|")
    for i, oa, ob, fa, fb in rows:
        print(f"| {i} | {oa} | {ob} | {fa:.1f} | {fb:.1f} |")
    print(f"\nsame outcome on {same} of {len(rows)} scenes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
