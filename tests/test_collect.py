"""Demonstration collection: only successes are kept, discards are counted and never
retried, resume tops up exactly the missing demonstrations, a kill leaves a clean buffer."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from forcediff.collect import CollectionError, collect_demos, default_dataset_path
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.task import train_seed

ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 2, "success_step": 5,
       "max_steps": 12}
AGENT = {"_target_": "_trace_env.CountingAgent"}
ROOT = Path(__file__).resolve().parents[1]


def seeds_of(path):
    return ReplayBuffer.open(path, mode="r").meta_values("seed")


def test_only_successes_kept_and_resume_tops_up_exactly(tmp_path):
    out = tmp_path / "demos.zarr"
    r1 = collect_demos(out, 3, env=ENV, agent=AGENT, workers=1, progress=False)
    assert r1.added == 3 and r1.discarded == 2 and r1.discarded_by_outcome == {"timeout": 2}
    assert seeds_of(out) == [train_seed(0), train_seed(2), train_seed(4)]
    r2 = collect_demos(out, 5, env=ENV, agent=AGENT, workers=1, progress=False)
    # seeds 1 and 3 were discarded before and are not retried; 5 and 7 fail, 6 and 8 succeed
    assert r2.added == 2 and r2.discarded == 2
    assert seeds_of(out) == [train_seed(i) for i in (0, 2, 4, 6, 8)]
    buf = ReplayBuffer.open(out, mode="r")
    assert all(buf.episode_meta(i)["outcome"] == "success" for i in range(buf.n_episodes))
    assert buf.meta_values("agent_spec") == [AGENT] * 5     # each episode records its agent's settings
    r3 = collect_demos(out, 5, env=ENV, agent=AGENT, workers=1, progress=False)
    assert r3.added == 0 and r3.attempts == 0


def test_worker_processes_fill_the_buffer(tmp_path):
    out = tmp_path / "demos.zarr"
    r = collect_demos(out, 4, env=ENV, agent=AGENT, workers=2, progress=False)
    assert r.added == 4
    seeds = seeds_of(out)
    assert len(set(seeds)) == 4 and all(s % 2 == 0 for s in seeds)


def test_agent_that_keeps_failing_stops_with_a_clear_error(tmp_path):
    env = dict(ENV, success_every=None)
    with pytest.raises(CollectionError, match="gave up after 7 attempts.*keeps failing"):
        collect_demos(tmp_path / "d.zarr", 2, env=env, agent=AGENT, workers=1, max_attempts=7,
                      progress=False)


def test_default_path_is_keyed_by_task_and_size():
    assert default_dataset_path("sim_cabinet", 5) != default_dataset_path("sim_cabinet", 100)
    assert default_dataset_path("sim_cabinet", 5).parts[-2:] == ("sim_cabinet", "demos_5.zarr")


def test_killed_collection_keeps_every_completed_demonstration(tmp_path):
    out = tmp_path / "demos.zarr"
    cmd = [sys.executable, str(ROOT / "experiments" / "collect_sim_demos.py"), "n_demos=50",
           f"out={out}", "workers=1", "progress=false", "env._target_=_trace_env.ForceTraceEnv",
           "+env.success_every=1", "+env.success_step=6", "+env.step_sleep=0.01",
           "agent._target_=_trace_env.CountingAgent", f"hydra.run.dir={tmp_path}/hydra"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "tests"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 60
    while time.time() < deadline:
        time.sleep(0.3)
        try:
            if out.exists() and ReplayBuffer.open(out, mode="r").n_episodes >= 3:
                break
        except Exception:
            pass
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    buf = ReplayBuffer.open(out, mode="a")  # reopens cleanly for appending after the kill
    n = buf.n_episodes
    assert n >= 3
    for i in range(n):
        ep = buf.get_episode(i)
        assert ep["action"].shape == (6, 8)
        np.testing.assert_allclose(ep["action"][:, 0], 0.001 * np.arange(1, 7), atol=1e-6)
    buf.close()
    # and it resumes on top of what survived
    r = collect_demos(out, n + 2, env=dict(ENV, success_every=1), agent=AGENT, workers=1,
                      progress=False)
    assert r.added == 2 and ReplayBuffer.open(out, mode="r").n_episodes == n + 2


UNGUARDED_SCRIPT = """
import sys
from forcediff.collect import ensure_dataset
ensure_dataset(sys.argv[1], n_demos=1, workers=2, max_attempts=1,
               env={"_target_": "forcediff.sim.env.CabinetEnv", "camera": False})
"""


def test_unguarded_script_fails_with_the_fix_instead_of_waiting_forever(tmp_path):
    """A script calling ensure_dataset at top level (no __main__ guard) with worker processes:
    each spawned worker re-imports it; there the call must stop with the fix, not wait for the
    lock its parent holds."""
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "d.zarr")], capture_output=True,
                          text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode != 0
    assert 'if __name__ == "__main__":' in proc.stderr and "CollectionError" in proc.stderr


def _buffer_from(path, metas):
    from forcediff.data.synthetic import synthetic_episode

    buf = ReplayBuffer.create(path, overwrite=True)
    for i, meta in enumerate(metas):
        buf.add_episode(synthetic_episode(5, i), {"seed": i, "outcome": "success", **meta})
    buf.close()
    return path


def test_a_buffer_collected_otherwise_is_named_and_never_topped_up(tmp_path):
    from forcediff.collect import collection_mismatch, ensure_dataset

    operator = {"_target_": "forcediff.operator.agent.OperatorAgent"}
    offsets = {"p_chunk": 0.4, "sigma": 0.008, "max_offset": 0.016, "p_overshoot": 0.5}
    recorded = {**offsets, "chunk": 8, "overshoot_min": 0.03, "overshoot_max": 0.08}   # all fields
    path = _buffer_from(tmp_path / "d.zarr", [{"agent": "operator", "perturbation": recorded}] * 2)
    assert collection_mismatch(path, operator, offsets) is None
    assert collection_mismatch(tmp_path / "absent.zarr", operator, None) is None
    why = collection_mismatch(path, operator, {**offsets, "p_chunk": 0.0})
    assert why.startswith("2 of its demonstrations were collected with perturbation {'p_chunk': 0.4")
    assert "this collection uses {'p_chunk': 0.0" in why
    assert collection_mismatch(path, operator, None).endswith("this collection uses None")
    assert collection_mismatch(path, None, offsets) == (
        "its demonstrations were collected by ['operator'], this collection uses 'scripted_expert'")
    tuned = {**operator, "push_lead_m": 0.02}
    spec_path = _buffer_from(tmp_path / "s.zarr", [{"agent": "operator", "agent_spec": tuned}])
    assert collection_mismatch(spec_path, tuned, None) is None
    assert collection_mismatch(spec_path, operator, None) == (
        f"1 of its demonstrations were collected with agent settings {tuned}, "
        f"this collection uses {operator}")
    legacy = _buffer_from(tmp_path / "old.zarr", [{}])           # no record: not judged
    assert collection_mismatch(legacy, operator, offsets) is None
    with pytest.raises(CollectionError, match=r"cannot top up .*d.zarr \(2 of 3 demonstrations\): 2 of its"):
        ensure_dataset(path, 3, agent=operator, perturbation={**offsets, "p_chunk": 0.0}, workers=0)
    assert ReplayBuffer.open(path, mode="r").n_episodes == 2


def test_the_study_refuses_its_own_dataset_collected_otherwise(tmp_path):
    from forcediff.study.log import Log
    from forcediff.study.plan import parse_args
    from forcediff.study.training import collect

    path = _buffer_from(tmp_path / "d.zarr", [{"agent": "scripted_expert"}])
    opts = parse_args(["scale=test", f"out={tmp_path / 'out'}"])[0]
    task = {"dataset_path": str(path), "n_demos": 1, "n_val_demos": 0,
            "agent": {"_target_": "forcediff.operator.agent.OperatorAgent"}}
    with pytest.raises(SystemExit, match=r"collect: .*d.zarr: its demonstrations were collected by "
                                         r"\['scripted_expert'\].*or pass dataset="):
        collect(opts, task, Log(tmp_path / "out"))
    assert collect({**opts, "dataset": str(path)}, task, Log(tmp_path / "out")) == path   # as it is
