"""The desk study's shipped policy (results/desk/wrench_tactile/): small enough to commit,
loaded by forcediff.load_policy, and run by eval.py on one scene of its own training env."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import forcediff

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "results" / "desk" / "wrench_tactile"
MAX_BYTES = 60 * 2**20

pytestmark = pytest.mark.skipif(not (SHIPPED / "config.json").is_file(),
                                reason="the desk study has not shipped its policy yet")


def test_shipped_policy_is_a_small_int8_export_of_the_desk_env():
    size = sum(p.stat().st_size for p in SHIPPED.iterdir() if p.is_file())
    assert size <= MAX_BYTES, f"{size / 2**20:.1f} MB"
    cfg = json.loads((SHIPPED / "config.json").read_text())
    assert cfg["dtype"] == "int8" and cfg["modalities"] == {"wrench": True, "tactile": True}
    assert cfg["env"]["n_obstacles"] == [16, 20]      # the desk density it was trained on
    policy = forcediff.load_policy(SHIPPED)
    assert policy.modalities == {"wrench": True, "tactile": True}


@pytest.mark.slow
def test_shipped_policy_runs_one_evaluation_episode_with_eval_py(tmp_path):
    out = tmp_path / "eval"
    r = subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={SHIPPED}", "n_scenes=1",
                        "workers=1", "n_videos=0", f"out={out}"], cwd=ROOT, capture_output=True, text=True,
                       timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 1 and s["success"] + s["timeout"] + s["excessive_force"] == 1
    assert (out / "episodes" / "episode_0000.npz").is_file()
