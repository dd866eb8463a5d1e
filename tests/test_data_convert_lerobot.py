"""LeRobotDataset v3.0 export and import through the convert CLI: exact round trip of every
non-video key and of the episode records, camera frames within the codec's error (PSNR),
info.json / stats.json / episodes table contents, refusals naming the feature; and (slow,
where a LeRobot venv exists) the export read by LeRobot's own LeRobotDataset."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from forcediff.data.convert import main
from forcediff.data.lerobot import FEATURES, VIDEO_FEATURE, psnr, read_video
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode
from forcediff.schema import ALL_FIELDS

ROOT = Path(__file__).resolve().parents[1]
LENGTHS = (9, 14, 11)
MIN_PSNR_DB = 35.0
"""The export's camera frames must come back at least this close (smooth frames, crf 10)."""


def _frames(T: int, seed: int) -> np.ndarray:
    """Smooth moving colour gradients (T, 128, 128, 3), like a camera view rather than noise."""
    y, x = np.mgrid[0:128, 0:128] / 127.0
    t = np.arange(T)[:, None, None] / T
    rgb = [0.5 + 0.4 * np.sin(2 * np.pi * (x + t + 0.1 * seed)), 0.5 + 0.4 * np.cos(2 * np.pi * (y - t)),
           np.broadcast_to(0.3 + 0.4 * x * y, (T, 128, 128))]
    return (np.stack(rgb, axis=-1) * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def buffer(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("src") / "demos.zarr"
    buf = ReplayBuffer.create(path)
    for i, T in enumerate(LENGTHS):
        arrays = synthetic_episode(T, seed=i)
        arrays["camera"] = _frames(T, i)
        buf.add_episode(arrays, meta={"seed": 100 + i, "outcome": "success" if i != 1 else "timeout",
                                      "source": "sim", "agent": "expert"})
    buf.close()
    return path


@pytest.fixture(scope="module")
def exported(buffer, tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("lerobot") / "forcediff_cabinet"
    assert main(["to-lerobot", str(buffer), str(dst)]) == 0
    return dst


def test_round_trip_is_exact_except_video_within_codec_error(buffer, exported, tmp_path):
    back = tmp_path / "back.zarr"
    assert main(["from-lerobot", str(exported), str(back)]) == 0
    a, b = ReplayBuffer.open(buffer), ReplayBuffer.open(back)
    assert list(b.episode_lengths()) == list(LENGTHS)
    for k in ALL_FIELDS:
        if k != "camera":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
            assert b[k].dtype == ALL_FIELDS[k].dtype
    for i in range(len(LENGTHS)):
        assert b.episode_meta(i) == a.episode_meta(i)      # seed, outcome, source, agent, length
    db = psnr(a["camera"], b["camera"])
    print(f"camera PSNR after the H.264 round trip: {db:.1f} dB")
    assert MIN_PSNR_DB <= db < float("inf")


def test_export_metadata_follows_lerobot_v3(buffer, exported):
    import pandas as pd
    import pyarrow.parquet as pq

    info = json.loads((exported / "meta" / "info.json").read_text())
    n = sum(LENGTHS)
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_frames"]) == \
        ("v3.0", 10, 3, n)
    f = info["features"]
    assert f["observation.state"]["names"] == ["x", "y", "z", "qx", "qy", "qz", "qw"]
    assert f["observation.wrench"]["unit"] == "N, N·m" and f["observation.pressure"]["unit"] == "kPa"
    assert f["observation.tactile"]["shape"] == [2, 49, 3] and f["action"]["shape"] == [8]
    assert f[VIDEO_FEATURE]["dtype"] == "video" and f[VIDEO_FEATURE]["shape"] == [128, 128, 3]
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    act = ReplayBuffer.open(buffer)["action"].astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], act.mean(0))
    np.testing.assert_allclose(stats["action"]["q50"], np.quantile(act, 0.5, axis=0))
    assert stats["action"]["count"] == [n] and np.shape(stats[VIDEO_FEATURE]["mean"]) == (3, 1, 1)
    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == list(LENGTHS)
    assert [e["dataset_from_index"] for e in eps] == [0, 9, 23]
    assert [e[f"videos/{VIDEO_FEATURE}/from_timestamp"] for e in eps] == [0.0, 0.9, 2.3]
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert data.num_rows == n and set(data.column_names) == (set(FEATURES) - {VIDEO_FEATURE}) | {
        "timestamp", "frame_index", "episode_index", "index", "task_index"}
    assert data.column("frame_index").to_pylist()[9:11] == [0, 1]
    assert pd.read_parquet(exported / "meta" / "tasks.parquet")["task_index"].tolist() == [0]
    frames = read_video(exported / f"videos/{VIDEO_FEATURE}/chunk-000/file-000.mp4", fps=10)
    assert sorted(frames) == list(range(n))               # frame i presented at i / fps


def test_import_refuses_a_dataset_without_a_forcediff_feature(exported, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    info = json.loads((broken / "meta" / "info.json").read_text())
    del info["features"]["observation.wrench"]
    (broken / "meta" / "info.json").write_text(json.dumps(info))
    assert main(["from-lerobot", str(broken), str(tmp_path / "x.zarr")]) == 2
    assert "observation.wrench" in capsys.readouterr().err
    assert main(["to-lerobot", str(tmp_path / "nothing.zarr"), str(tmp_path / "y")]) == 2


LEROBOT_PYTHON = os.environ.get("FORCEDIFF_LEROBOT_PYTHON", str(ROOT / ".venv-lerobot" / "bin" / "python"))
LOAD_WITH_LEROBOT = """
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/forcediff_cabinet", root=sys.argv[1])
out = {"len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "items": {}}
for i in (0, 10, len(ds) - 1):
    item = ds[i]
    out["items"][i] = {k: np.asarray(item[k]).tolist() for k in
                       ("observation.state", "observation.wrench", "observation.pressure", "action",
                        "observation.images.camera", "episode_index", "frame_index")}
    out["items"][i]["tactile_sum"] = float(np.asarray(item["observation.tactile"], np.float64).sum())
print(json.dumps(out))
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path(LEROBOT_PYTHON).exists(),
                    reason="no LeRobot venv (bash scripts/make_lerobot_venv.sh, or FORCEDIFF_LEROBOT_PYTHON)")
def test_export_loads_with_lerobots_own_dataset(buffer, exported):
    r = subprocess.run([LEROBOT_PYTHON, "-c", LOAD_WITH_LEROBOT, str(exported)], capture_output=True,
                       text=True, timeout=600, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert r.returncode == 0, r.stderr[-4000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert (got["len"], got["episodes"], got["fps"]) == (sum(LENGTHS), len(LENGTHS), 10)
    src = ReplayBuffer.open(buffer)
    for i, item in got["items"].items():
        i = int(i)
        np.testing.assert_array_equal(np.float32(item["observation.state"]), src["tcp_pose"][i])
        np.testing.assert_array_equal(np.float32(item["action"]), src["action"][i])
        np.testing.assert_array_equal(np.float32(item["observation.wrench"]), src["wrench"][i])
        assert item["tactile_sum"] == pytest.approx(float(src["tactile"][i].astype(np.float64).sum()))
        cam = np.asarray(item["observation.images.camera"])        # (3, H, W) float in [0, 1]
        assert cam.shape == (3, 128, 128)
        assert psnr(np.round(cam.transpose(1, 2, 0) * 255).astype(np.uint8), src["camera"][i]) >= MIN_PSNR_DB
