"""Diffusion Policy replay buffer import (``from-dp``): a zarr v2 buffer in Diffusion Policy's
layout, written here with zarr's v2 format, converted through the CLI entry point; key
mapping, casting and resizing at the boundary, zero-filled modalities and the refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from forcediff.data.convert import ConversionError, main
from forcediff.data.diffusion_policy import ZERO_FILLED, import_diffusion_policy
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.workspace.training_data import check_zero_filled

LENGTHS = (5, 7)


DP_KEYS = ("camera_0", "robot_eef_pose", "action", "pressure")


def _dp_buffer(path: Path, keys=DP_KEYS) -> dict[str, np.ndarray]:
    """Diffusion Policy's layout: data/<key> concatenated over episodes, meta/episode_ends."""
    rng = np.random.default_rng(0)
    T = sum(LENGTHS)
    colours = np.repeat(np.arange(len(LENGTHS)) * 100 + 20, LENGTHS).astype(np.uint8)
    quat = rng.normal(size=(T, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pose = np.concatenate([rng.uniform(-0.3, 0.3, (T, 3)), quat], axis=1)  # float64, as DP stores it
    action = np.concatenate([pose[::-1], rng.integers(0, 2, (T, 1))], axis=1)
    arrays = {"camera_0": np.broadcast_to(colours[:, None, None, None], (T, 96, 96, 3)).copy(),
              "robot_eef_pose": pose, "action": action,
              "pressure": rng.normal(size=(T, 1)).astype(np.float32),
              "tactile": rng.normal(size=(T, 2, 49, 3)).astype(np.float32)}
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    for k in keys:
        a = data.create_array(k, shape=arrays[k].shape, dtype=arrays[k].dtype,
                              chunks=(4, *arrays[k].shape[1:]))
        a[:] = arrays[k]
    ends = meta.create_array("episode_ends", shape=(len(LENGTHS),), dtype=np.int64)
    ends[:] = np.cumsum(LENGTHS)
    return arrays


def test_cli_imports_mapped_keys_casts_resizes_and_zero_fills(tmp_path, capsys):
    src, dst = tmp_path / "dp.zarr", tmp_path / "fd.zarr"
    arrays = _dp_buffer(src)
    assert zarr.open_group(str(src), mode="r").metadata.zarr_format == 2
    rc = main(["from-dp", str(src), str(dst), "--map", "camera=camera_0", "--map", "tcp_pose=robot_eef_pose",
               "--zero-fill", "wrench", "--zero-fill", "tactile"])
    assert rc == 0, capsys.readouterr().err
    buf = ReplayBuffer.open(dst)
    assert buf.n_episodes == 2 and list(buf.episode_lengths()) == list(LENGTHS)
    np.testing.assert_array_equal(buf["tcp_pose"], arrays["robot_eef_pose"].astype(np.float32))
    np.testing.assert_array_equal(buf["action"], arrays["action"].astype(np.float32))
    np.testing.assert_array_equal(buf["pressure"], arrays["pressure"])
    cam = buf["camera"]
    assert cam.shape == (12, 128, 128, 3) and cam.dtype == np.uint8
    assert (cam[:5] == 20).all() and (cam[5:] == 120).all()        # resized, values kept
    assert not buf["wrench"].any() and not buf["tactile"].any()
    meta = buf.episode_meta(1)
    assert meta[ZERO_FILLED] == ["wrench", "tactile"] and meta["source_episode"] == 1
    assert meta["mapping"]["camera"] == "camera_0"
    # training refuses a policy that would see a zero-filled modality, accepts the masked one
    with pytest.raises(ValueError, match="zero-filled.*masks wrench"):
        check_zero_filled(buf, [0, 1], {"wrench": True, "tactile": False})
    check_zero_filled(buf, [0, 1], {"wrench": False, "tactile": False})


def test_missing_key_is_refused_naming_it_unless_zero_filled(tmp_path, capsys):
    src = tmp_path / "dp.zarr"
    _dp_buffer(src)
    common = ["from-dp", str(src), str(tmp_path / "out.zarr"), "--map", "camera=camera_0",
              "--map", "tcp_pose=robot_eef_pose"]
    assert main(common + ["--zero-fill", "tactile"]) == 2
    err = capsys.readouterr().err
    assert "'wrench'" in err and "--zero-fill wrench" in err
    assert not (tmp_path / "out.zarr").exists()                     # refused before writing
    with pytest.raises(ConversionError, match="only the maskable"):
        import_diffusion_policy(src, tmp_path / "o2.zarr", {"tcp_pose": "robot_eef_pose"},
                                zero_fill=["camera", "wrench", "tactile"])
    with pytest.raises(ConversionError, match="'tcp_pose'"):
        import_diffusion_policy(src, tmp_path / "o3.zarr", {"camera": "camera_0"},
                                zero_fill=["wrench", "tactile"])


def test_incompatible_shape_and_foreign_store_are_refused(tmp_path):
    src = tmp_path / "dp.zarr"
    _dp_buffer(src, keys=("camera_0", "robot_eef_pose", "action", "pressure", "tactile"))
    with pytest.raises(ConversionError, match=r"'robot_eef_pose' \(for 'wrench'\).*\(7,\).*\(6,\)"):
        import_diffusion_policy(src, tmp_path / "o.zarr", {"camera": "camera_0", "tcp_pose": "robot_eef_pose",
                                                          "wrench": "robot_eef_pose"})
    assert not (tmp_path / "o.zarr").exists()                        # no half-written buffer left
    fd = tmp_path / "fd.zarr"
    ReplayBuffer.create(fd).close()                                  # zarr v3: not Diffusion Policy's
    with pytest.raises(ConversionError, match="not a Diffusion Policy replay buffer"):
        import_diffusion_policy(fd, tmp_path / "o2.zarr")
