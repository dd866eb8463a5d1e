"""Target alignment of evaluation episodes: the offset at the target's depth is read at the
first observation that deep, scenes are rebuilt from their seeds, and the script reports them."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from forcediff.analysis.records import EpisodeRecord, write_record
from forcediff.analysis.target_alignment import (
    alignment_summary,
    alignment_table,
    episode_alignment,
    target_positions,
)
from forcediff.sim.env import CabinetEnv
from forcediff.task import eval_seed

ROOT = Path(__file__).resolve().parents[1]
ENV = {"_target_": "forcediff.sim.env.CabinetEnv", "n_obstacles": [16, 20]}


def trace(xs, ys):
    return np.stack([xs, ys, np.full(len(xs), 0.06)], axis=1)


def test_offset_is_read_where_the_tcp_first_reaches_the_depth():
    xs = np.array([0.0, 0.2, 0.40, 0.45, 0.47, 0.46])
    ys = np.array([0.0, 0.01, 0.02, 0.05, 0.07, 0.076])
    a = episode_alignment(trace(xs, ys), (0.49, 0.076), index=3, outcome="timeout")
    # depth margin 0.06: x > 0.43 first at observation 3 (x = 0.45), y 0.05 -> offset -0.026
    assert a.reached_depth and a.step_at_depth == 3
    assert np.isclose(a.lateral_at_depth, 0.05 - 0.076) and np.isclose(a.min_lateral_after, 0.0, atol=1e-12)
    shallow = episode_alignment(trace(xs * 0.5, ys), (0.49, 0.076))
    assert not shallow.reached_depth and shallow.lateral_at_depth is None
    s = alignment_summary([a, shallow])
    assert s == {"n": 2, "reached_depth": 1, "in_lane": 1, "median_abs_lateral_at_depth_m": abs(0.05 - 0.076)}


def record(i, tcp):
    T = len(tcp)
    return EpisodeRecord(policy="p", seed=eval_seed(i), index=i, outcome="timeout", success_time=None,
                         n_steps=T - 1, f_net=np.zeros(T), f_peak=np.zeros(T), tcp_pos=tcp,
                         action=np.zeros((T - 1, 8)))


def test_scenes_are_rebuilt_from_the_seed_and_the_script_reports(tmp_path):
    env = CabinetEnv(n_obstacles=[16, 20], camera=False)
    (t0,) = target_positions(env, [eval_seed(41)])
    obs, info = env.reset(seed=eval_seed(41))
    np.testing.assert_array_equal(t0, np.asarray(info["privileged"]["target_pose"][:2]))
    # a TCP that drives straight to 2 cm beside the target
    xs = np.linspace(0.0, t0[0], 20)
    rec = record(41, trace(xs, np.full(20, t0[1] + 0.02)))
    (row,) = alignment_table([rec], env)
    assert row.index == 41 and np.isclose(row.lateral_at_depth, 0.02, atol=1e-6)
    write_record(tmp_path, rec)
    (tmp_path / "evaluation.json").write_text(json.dumps({"config": {"env": ENV}}))
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "target_alignment.py"), str(tmp_path),
                          "--json", str(tmp_path / "a.json")], capture_output=True, text=True, check=True)
    assert "1 of 1 episodes reached the target's depth, 1 of them within 30 mm" in out.stdout
    assert json.loads((tmp_path / "a.json").read_text())["summary"]["in_lane"] == 1
