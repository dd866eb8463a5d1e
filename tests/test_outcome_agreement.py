"""experiments/benchmarks/outcome_agreement.py on records written to disk."""

import importlib.util
from pathlib import Path

import numpy as np

from forcediff.analysis.records import write_record
from forcediff.analysis.synthetic import synthetic_records

ROOT = Path(__file__).resolve().parents[1]


def _script():
    path = ROOT / "experiments" / "benchmarks" / "outcome_agreement.py"
    spec = importlib.util.spec_from_file_location("outcome_agreement", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_agreement_counts_scenes_both_recorded_with_the_same_outcome(tmp_path, capsys):
    mod = _script()
    a = synthetic_records("wrench_tactile", n=6, n_steps=30, seed=0)
    b = synthetic_records("wrench_tactile", n=6, n_steps=30, seed=0)
    b[2].outcome = "success" if a[2].outcome != "success" else "timeout"   # one scene differs
    for r in a:
        write_record(tmp_path / "a", r)
    for r in b[:5]:                                                         # scene 5 only in A
        write_record(tmp_path / "b", r)
    rows, same = mod.agreement(tmp_path / "a", tmp_path / "b")
    assert [r[0] for r in rows] == [0, 1, 2, 3, 4] and same == 4
    assert rows[0][3] == np.max(a[0].f_net)
    assert mod.main([str(tmp_path / "a"), str(tmp_path / "b"), "--names", "fp32", "int8"]) == 0
    assert "same outcome on 4 of 5 scenes" in capsys.readouterr().out
    assert mod.main([str(tmp_path / "a"), str(tmp_path / "empty")]) == 1
