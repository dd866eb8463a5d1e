"""Frozen encoders and their cached features: fixed crops, a cache beside the buffer built once
and rebuilt when the encoder's weights or the crop change, the same loss from cached features
as from running the encoders (fixed seed; K crops, masks and modality dropout included), frozen
weights that do not train, and a training run that reads the cache instead of the images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from forcediff.data.dataset import SequenceDataset
from forcediff.data.normalizer import Normalizer
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode
from forcediff.model.feature_cache import cache_dir, cached_inputs, encode_frames, load_or_compute
from forcediff.model.frozen import CAMERA_FEATURE, TACTILE_FEATURE, fixed_crop_offsets
from forcediff.model.policy import DiffusionPolicy
from forcediff.model.vision import crop_images

DESK = dict(down_dims=[16, 32, 64], camera_resize=[64, 64], crop_size=[58, 58])


@pytest.fixture()
def buffer(tmp_path) -> Path:
    path = tmp_path / "demos.zarr"
    buf = ReplayBuffer.create(path)
    for i in range(2):
        buf.add_episode(synthetic_episode(12 + 3 * i, seed=i), {"seed": i, "source": "synthetic"})
    buf.close()
    return path


def _policy(modalities=None, **kw) -> DiffusionPolicy:
    torch.manual_seed(0)
    p = DiffusionPolicy(modalities or {"wrench": True, "tactile": True}, **{**DESK, **kw})
    p.set_normalizer(Normalizer().fit(synthetic_episode(60, seed=5)))
    return p


def test_fixed_crop_zero_is_the_evaluation_centre_crop():
    off = fixed_crop_offsets((64, 64), (58, 58), 4)
    assert off.shape == (4, 2) and off[0].tolist() == [3, 3] and bool((off >= 0).all() & (off <= 6).all())
    x = torch.rand(2, 3, 64, 64)
    from forcediff.model.frozen import crop_at

    assert torch.equal(crop_at(x, off[:1].expand(2, 2), (58, 58)), crop_images(x, (58, 58), random=False))


def test_cache_is_built_once_then_read_and_holds_each_frames_features(buffer):
    p = _policy(freeze_camera=True, freeze_tactile=True)
    buf = ReplayBuffer.open(buffer)
    extra, replaced = cached_inputs(p, buf, buffer, progress=False)
    assert replaced == ["camera", "tactile"] and (cache_dir(buffer) / "camera.npz").is_file()
    assert extra[CAMERA_FEATURE].shape == (buf.n_steps, 1, 512)
    assert extra[TACTILE_FEATURE].shape == (buf.n_steps, 512)
    frames = buf.zarr_array("camera")[5:7]
    np.testing.assert_allclose(extra[CAMERA_FEATURE][5:7], encode_frames(p, "camera", frames),
                               rtol=1e-5, atol=1e-6)
    with torch.no_grad():   # independently: /255, area resize, centre crop, the policy's encoder
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(64, 64), mode="area")
        ref = p.obs_encoder.camera(crop_images(x, (58, 58), random=False))
    np.testing.assert_allclose(extra[CAMERA_FEATURE][5:7, 0], ref.numpy(), rtol=1e-4, atol=1e-5)
    _, again = load_or_compute(p, "camera", buf, buffer, progress=False)
    assert again is False


def test_cache_is_rebuilt_when_the_weights_or_the_crop_change(buffer):
    buf = ReplayBuffer.open(buffer)
    p = _policy(freeze_camera=True)
    first, built = load_or_compute(p, "camera", buf, buffer, progress=False)
    assert built
    with torch.no_grad():
        p.obs_encoder.camera.trunk[0].weight.mul_(1.5)
    changed, built = load_or_compute(p, "camera", buf, buffer, progress=False)
    assert built and not np.allclose(changed, first)
    _, built = load_or_compute(p, "camera", buf, buffer, progress=False)
    assert not built
    _, built = load_or_compute(_policy(freeze_camera=True, crop_size=[56, 56]), "camera", buf, buffer,
                               progress=False)
    assert built
    key = json.loads(str(np.load(cache_dir(buffer) / "camera.npz")["key"]))
    assert key["crop_size"] == [56, 56] and key["digest"].startswith("sha256:")


def _batches(buffer, policy, idx):
    buf = ReplayBuffer.open(buffer)
    extra, replaced = cached_inputs(policy, buf, buffer, progress=False)
    live = SequenceDataset(buf, horizon=16, n_obs_steps=2, n_action_steps=8).get_batch(idx)
    keys = [k for k in buf.keys if k not in replaced]
    cached = SequenceDataset(buf, horizon=16, n_obs_steps=2, n_action_steps=8, keys=keys,
                             extra=extra).get_batch(idx)
    assert "camera" not in cached and "camera" in live
    return live, cached


@pytest.mark.parametrize("setting", ["k1", "k3_dropout", "tactile_hidden"])
def test_cached_features_give_the_loss_of_running_the_frozen_encoders(buffer, setting):
    mods = {"wrench": True, "tactile": setting != "tactile_hidden"}
    p = _policy(mods, freeze_camera=True, freeze_tactile=True,
                frozen_crops=3 if setting == "k3_dropout" else 1)
    dropout = {"wrench": 0.0, "tactile": 0.5} if setting == "k3_dropout" else None
    live, cached = _batches(buffer, p, np.arange(0, 13, 2))
    p.train()
    torch.manual_seed(11)
    a = p.compute_losses(live, dropout)["loss"]
    torch.manual_seed(11)
    b = p.compute_losses(cached, dropout)["loss"]
    assert float(a.detach()) == pytest.approx(float(b.detach()), rel=1e-5, abs=1e-7)
    if setting == "k1":   # the frozen encoders do not train (and stay in eval mode); the rest does
        assert not p.obs_encoder.camera.training and not p.obs_encoder.tactile.training
        before = {k: v.clone() for k, v in p.state_dict().items()}
        opt = torch.optim.AdamW(p.parameters(), lr=1e-2)
        b.backward()
        opt.step()
        after = p.state_dict()
        enc = [k for k in after if k.startswith(("obs_encoder.camera.", "obs_encoder.tactile."))]
        assert enc and all(torch.equal(after[k], before[k]) for k in enc)
        assert any(not torch.equal(after[k], before[k]) for k in after if k.startswith("unet."))


def test_a_grown_buffer_encodes_only_its_new_episodes(buffer, monkeypatch):
    """Appended episodes (DAgger's rounds, a top-up) keep the cached rows: only the new frames
    are encoded, and the result equals a cache built from scratch. A rewritten buffer whose
    earlier episodes changed length is encoded again in full."""
    import forcediff.model.feature_cache as fc

    p = _policy(freeze_camera=True)
    first, _ = load_or_compute(p, "camera", ReplayBuffer.open(buffer), buffer, progress=False)
    buf = ReplayBuffer.open(buffer, mode="a")
    buf.add_episode(synthetic_episode(9, seed=7), {"seed": 7, "source": "synthetic"})
    buf.close()
    encoded = []
    real = fc.encode_frames
    monkeypatch.setattr(fc, "encode_frames",
                        lambda pol, raw, frames: encoded.append(len(frames)) or real(pol, raw, frames))
    grown = ReplayBuffer.open(buffer)
    feats, built = load_or_compute(p, "camera", grown, buffer, progress=False)
    assert built and encoded == [9] and feats.shape[0] == grown.n_steps == len(first) + 9
    np.testing.assert_array_equal(feats[: len(first)], first)
    np.testing.assert_allclose(feats[len(first):], real(p, "camera", grown.zarr_array("camera")[len(first):]),
                               rtol=1e-5, atol=1e-6)
    _, again = load_or_compute(p, "camera", grown, buffer, progress=False)
    assert not again and encoded == [9]

    other = buffer.with_name("other.zarr")     # the grown buffer's step count, other boundaries
    b2 = ReplayBuffer.create(other)
    for n, seed in ((13, 0), (14, 1), (9, 7)):
        b2.add_episode(synthetic_episode(n, seed=seed), {"seed": seed, "source": "synthetic"})
    b2.close()
    import shutil

    shutil.copytree(cache_dir(buffer), cache_dir(other))
    encoded.clear()
    load_or_compute(p, "camera", ReplayBuffer.open(other), other, progress=False)
    assert encoded == [36] and ReplayBuffer.open(other).n_steps == grown.n_steps
