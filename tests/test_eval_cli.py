"""`python eval.py` end to end: tiny checkpoints trained by train.py (scale=test, synthetic
buffer), rolled out in the real CabinetEnv on two evaluation scenes with a short step limit."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from forcediff.task import eval_seed

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow   # two train.py runs + two eval.py runs: ~1-2 min on 2 busy cores


def _run(args, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    r = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{args[0]} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    from forcediff.data.synthetic import make_synthetic_buffer

    d = tmp_path_factory.mktemp("evalcli")
    make_synthetic_buffer(d / "buf.zarr", 3, 30)
    out = {}
    for abl in ("baseline", "wrench_tactile"):
        _run([str(ROOT / "train.py"), f"+ablation={abl}", "scale=test", f"task.dataset_path={d / 'buf.zarr'}",
              f"run_dir={d / abl}"], cwd=d)
        out[abl] = d / abl / "checkpoints" / "latest.pt"
    return d, out


def test_eval_cli_one_checkpoint_two_scenes(checkpoints):
    d, ck = checkpoints
    out = d / "eval_one"
    r = _run([str(ROOT / "eval.py"), f"checkpoint={ck['wrench_tactile']}", "n_scenes=2", "max_steps=12",
              "workers=1", "n_videos=1", f"out={out}"], cwd=d)
    s = json.loads((out / "summary.json").read_text())
    for k in ("n", "success", "timeout", "excessive_force", "success_time_mean", "success_time_sem",
              "failed_reactions"):
        assert k in s
    assert s["n"] == 2 and s["success"] + s["timeout"] + s["excessive_force"] == 2
    assert s["seeds"] == [eval_seed(0), eval_seed(1)] and s["modalities"] == {"wrench": True, "tactile": True}
    assert s["policy"] == "wrench_tactile" and s["steps"] <= 24
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["episode_0000.npz", "episode_0001.npz"]
    assert (out / "videos" / "episode_0000.mp4").stat().st_size > 1000
    assert (out / "table.md").exists() and (out / "heatmaps.png").exists()
    assert "wrench_tactile: " in r.stdout


def test_eval_cli_several_checkpoints_same_scenes_and_combined_table(checkpoints):
    d, ck = checkpoints
    out = d / "eval_two"
    _run([str(ROOT / "eval.py"), f"checkpoints=[{ck['baseline']},{ck['wrench_tactile']}]", "n_scenes=2",
          "max_steps=10", "workers=2", "n_videos=0", f"out={out}"], cwd=d)
    seeds = {p: json.loads((out / p / "summary.json").read_text())["seeds"]
             for p in ("baseline", "wrench_tactile")}
    assert seeds["baseline"] == seeds["wrench_tactile"] == [eval_seed(0), eval_seed(1)]
    table = (out / "table.md").read_text()
    assert "| baseline | 2 |" in table and "| wrench_tactile | 2 |" in table
    assert json.loads((out / "baseline" / "summary.json").read_text())["modalities"] == {"wrench": False,
                                                                                          "tactile": False}


def test_modality_influence_on_real_trained_policies_respects_their_masks(checkpoints):
    """On the real DiffusionPolicy: masked modalities change nothing (exactly), visible ones do."""
    from forcediff import load_policy
    from forcediff.analysis.influence import modality_influence, observation_windows
    from forcediff.data.replay_buffer import ReplayBuffer

    d, ck = checkpoints
    buf = ReplayBuffer.open(d / "buf.zarr", mode="r")
    obs = observation_windows(buf, 6, seed=0)
    buf.close()
    base = modality_influence(load_policy(ck["baseline"]), obs, name="baseline", modes=("shuffle",))
    full = modality_influence(load_policy(ck["wrench_tactile"]), obs, name="wrench_tactile",
                              modes=("shuffle",))
    assert sorted(base.masked) == ["tactile", "wrench"] and full.masked == []
    for k in ("wrench", "tactile"):
        assert base.effects[k]["shuffle"]["pos_mm"] == 0.0
        assert full.effects[k]["shuffle"]["pos_mm"] > 0.0
    assert base.effects["camera"]["shuffle"]["pos_mm"] > 0.0


def test_eval_cli_reads_an_export_folder_and_resume_refuses_another_checkpoint(checkpoints):
    """`checkpoint=DIR` with the trainer's pickle-free checkpoints/best/; then resume=true into
    the same out with another checkpoint stops naming both."""
    d, ck = checkpoints
    best = ck["wrench_tactile"].parent / "best"
    out = d / "eval_export"
    _run([str(ROOT / "eval.py"), f"checkpoint={best}", "n_scenes=1", "max_steps=8", "workers=1",
          "n_videos=0", f"out={out}"], cwd=d)
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 1 and s["policy"] == "wrench_tactile" and s["checkpoint_id"].startswith("sha256:")
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    r = subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={ck['baseline']}",
                        "n_scenes=2", "max_steps=8", "workers=1", "n_videos=0", f"out={out}", "resume=true"],
                       cwd=d, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "resume:" in r.stderr
    assert str(best) in r.stderr and str(ck["baseline"]) in r.stderr
    assert json.loads((out / "summary.json").read_text())["n"] == 1      # the folder was left as it was


def test_eval_cli_guard_on_and_blend_hand_off_on_one_scene(checkpoints):
    """`guard=on execution.handoff=blend` reach the rollout: the records and summary say so, the
    resume identity holds them, and a resume without them is refused."""
    d, ck = checkpoints
    out = d / "eval_guard"
    args = [str(ROOT / "eval.py"), f"checkpoint={ck['baseline']}", "n_scenes=1", "max_steps=12", "workers=1",
            "n_videos=0", f"out={out}", "guard=on", "execution.handoff=blend"]
    _run(args, cwd=d)
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 1 and s["handoff"] == "blend" and "guard_active_steps" in s
    assert s["chunks"] >= 3 and s["max_jump_mm"] is not None   # 12 steps, a chunk every 4
    run = json.loads((out / "evaluation.json").read_text())["config"]
    assert run["guard"]["enabled"] is True and run["execution"]["handoff"] == "blend"
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    r = subprocess.run([sys.executable, *args[:-2], "resume=true"], cwd=d, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode != 0 and "other settings" in r.stderr
