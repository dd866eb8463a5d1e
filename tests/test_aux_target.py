"""The auxiliary target-localisation loss (policy.aux_target): the label's geometry, its mask,
the sidecar cache, the masked loss, off = the paper's policies unchanged, a smoke-scale train."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _trace_env import TargetTraceEnv, trace_target_pose
from conftest import compose_train_config
from test_modality_dropout import GOLDEN_LOSS

import forcediff
from forcediff.collect import collect_demos
from forcediff.data.aux_target import (
    AUX_TARGET_KEY,
    AUX_VALID_KEY,
    AuxTargetError,
    cache_path,
    episode_labels,
    load_or_compute_labels,
    valid_steps,
)
from forcediff.data.normalizer import Normalizer
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode
from forcediff.modalities import ABLATIONS
from forcediff.model.policy import DiffusionPolicy, aux_target_loss
from forcediff.schema import OBS_KEYS, SchemaError
from forcediff.workspace.config import ConfigError, validate_config
from forcediff.workspace.train import train
from forcediff.workspace.training_data import select_episodes, split_train_val

TINY = dict(down_dims=[16, 32], crop_size=[64, 64])
TARGET_ENV = {"_target_": "_trace_env.TargetTraceEnv", "success_every": 1, "success_step": 24,
              "max_steps": 30}
AUX_ON = {"enabled": True, "weight": 0.5, "scale": 0.1, "standardize": False, "hidden": 8}


def _yaw_quat(yaw):
    return [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]


def test_label_is_the_target_in_the_tcp_horizontal_frame_yaw_90():
    # TCP at (1, 2) facing +y (yaw 90°); the target 0.3 m along +x and 0.1 m along +y of the
    # cabinet is 0.1 m ahead of the TCP and 0.3 m to its right
    pose = np.array([[1.0, 2.0, 0.06, *_yaw_quat(np.pi / 2)], [1.0, 2.0, 0.06, *_yaw_quat(0.0)]])
    label, valid = episode_labels(pose, np.zeros((2, 8)), np.array([1.3, 2.1]))
    np.testing.assert_allclose(label, [[0.1, -0.3], [0.3, 0.1]], atol=1e-6)
    assert label.dtype == np.float32 and valid.tolist() == [True, True]


def test_mask_ends_at_the_first_suction_on_command():
    action = np.zeros((6, 8))
    action[[2, 4], 7] = 1.0          # suction on at step 2, off at 3, on again at 4
    assert valid_steps(action).tolist() == [True, True, False, False, False, False]
    assert valid_steps(np.zeros((3, 8))).all()


def _sim_buffer(path, seeds, source="sim"):
    buf = ReplayBuffer.create(path, overwrite=True)
    for s in seeds:
        ep = synthetic_episode(20, seed=s)
        ep["action"][:, 7] = 0.0
        ep["action"][12:, 7] = 1.0
        buf.add_episode(ep, {"seed": int(s), "outcome": "success", "source": source})
    return buf


def test_labels_cache_round_trip_and_refusals(tmp_path):
    buf = _sim_buffer(tmp_path / "demos.zarr", [5, 9])
    env = {"_target_": "_trace_env.TargetTraceEnv"}
    TargetTraceEnv.resets = 0
    first = load_or_compute_labels(buf, env)
    assert TargetTraceEnv.resets == 2 and cache_path(buf.path).name == "demos.zarr.aux_target.npz"
    again = load_or_compute_labels(buf, env)                    # from the cache: no env reset
    assert TargetTraceEnv.resets == 2
    for k in (AUX_TARGET_KEY, AUX_VALID_KEY):
        np.testing.assert_array_equal(first[k], again[k])
    assert first[AUX_TARGET_KEY].shape == (40, 2) and first[AUX_VALID_KEY].sum() == 24
    ep = buf.get_episode(1)
    expect, _ = episode_labels(ep["tcp_pose"], ep["action"], trace_target_pose(9)[:2])
    np.testing.assert_array_equal(first[AUX_TARGET_KEY][20:], expect)
    load_or_compute_labels(buf, {**env, "n_obstacles": [1, 2]})   # another scene spec: recomputed
    assert TargetTraceEnv.resets == 4
    cache_path(buf.path).write_bytes(b"not an npz")                # damage: recomputed, not trusted
    np.testing.assert_array_equal(load_or_compute_labels(buf, env)[AUX_TARGET_KEY], first[AUX_TARGET_KEY])
    real = _sim_buffer(tmp_path / "real.zarr", [1], source="real")
    with pytest.raises(AuxTargetError, match="recorded on the robot"):
        load_or_compute_labels(real, env)


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(64, seed=3)


def _batch(ep, b=4):
    out = {k: torch.stack([torch.from_numpy(ep[k][i:i + 2]) for i in range(b)]) for k in OBS_KEYS}
    out["action"] = torch.stack([torch.from_numpy(ep["action"][i:i + 16]) for i in range(b)])
    g = torch.Generator().manual_seed(2)
    out[AUX_TARGET_KEY] = 0.2 * torch.randn((b, 2, 2), generator=g)
    out[AUX_VALID_KEY] = torch.tensor([[True, True], [True, False], [False, True], [True, False]])[:b]
    return out


def test_loss_is_diffusion_plus_weighted_masked_mse_of_the_camera_feature(episode):
    torch.manual_seed(0)
    p = DiffusionPolicy(ABLATIONS["wrench_tactile"], aux_target=AUX_ON, **TINY)
    p.set_normalizer(Normalizer().fit(episode))
    p.eval()                                   # centred crop: the head's input is deterministic
    batch = _batch(episode)
    torch.manual_seed(7)
    parts = p.compute_losses(batch)
    # brute force: the camera ResNet on the current frame's centred crop, the head, then the MSE
    # averaged over the samples whose current step is valid (rows 0 and 2)
    with torch.no_grad():
        nobs = p.normalize_obs(batch)
        cam = p.obs_encoder.camera(nobs["camera"][:, 1, :, 32:96, 32:96])
        pred = p.aux_head(cam)
    label = batch[AUX_TARGET_KEY][:, 1] / 0.1
    brute = sum(float(((pred[i] - label[i]) ** 2).mean()) for i in (0, 2)) / 2
    parts = {k: float(v.detach()) for k, v in parts.items()}
    assert parts["aux_loss"] == pytest.approx(brute, rel=1e-5)
    assert parts["loss"] == pytest.approx(parts["diffusion_loss"] + 0.5 * brute, rel=1e-6)
    torch.manual_seed(7)
    assert float(p.compute_loss(batch).detach()) == parts["loss"]
    # the diffusion part is the plain policy's (the head is built after every other module)
    torch.manual_seed(0)
    plain = DiffusionPolicy(ABLATIONS["wrench_tactile"], **TINY)
    plain.set_normalizer(Normalizer().fit(episode))
    torch.manual_seed(7)
    assert float(plain.eval().compute_loss(batch).detach()) == parts["diffusion_loss"]
    assert float(aux_target_loss(pred, label, torch.zeros(4, dtype=torch.bool))) == 0.0
    missing = {k: v for k, v in batch.items() if k != AUX_VALID_KEY}
    with pytest.raises(SchemaError, match=AUX_VALID_KEY):
        p.compute_loss(missing)


def test_standardize_centres_and_scales_each_component_by_the_training_labels(episode):
    torch.manual_seed(0)
    p = DiffusionPolicy(ABLATIONS["wrench_tactile"], aux_target={**AUX_ON, "standardize": True}, **TINY)
    p.set_normalizer(Normalizer().fit(episode))
    p.eval()
    labels = np.stack([0.05 + 0.3 * np.linspace(0, 1, 50), -0.02 + 0.01 * np.cos(np.arange(50))], axis=1)
    valid = np.arange(50) % 3 != 0
    p.set_aux_label_stats(labels, valid)
    kept = labels[valid]
    np.testing.assert_allclose(p.aux_center.numpy(), kept.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(p.aux_scale.numpy(), kept.std(axis=0, ddof=1), rtol=1e-6)
    batch = _batch(episode)
    with torch.no_grad():
        cam = p.obs_encoder.camera(p.normalize_obs(batch)["camera"][:, 1, :, 32:96, 32:96])
        pred = p.aux_head(cam)
    label = (batch[AUX_TARGET_KEY][:, 1] - torch.from_numpy(kept.mean(axis=0)).float()) \
        / torch.from_numpy(kept.std(axis=0, ddof=1)).float()
    brute = sum(float(((pred[i] - label[i]) ** 2).mean()) for i in (0, 2)) / 2
    assert float(p.compute_losses(batch)["aux_loss"].detach()) == pytest.approx(brute, rel=1e-5)
    # the fitted transform travels in the state dict
    q = DiffusionPolicy(ABLATIONS["wrench_tactile"], aux_target={**AUX_ON, "standardize": True}, **TINY)
    q.load_state_dict(p.state_dict())
    assert torch.equal(q.aux_center, p.aux_center) and torch.equal(q.aux_scale, p.aux_scale)
    # standardize off (AUX_ON): the label is divided by `scale`, whatever the labels
    off = DiffusionPolicy(ABLATIONS["wrench_tactile"], aux_target=AUX_ON, **TINY)
    off.set_aux_label_stats(labels, valid)
    assert off.aux_center.tolist() == [0.0, 0.0] and off.aux_scale.tolist() == pytest.approx([0.1, 0.1])
    with pytest.raises(ValueError, match="valid labels"):
        p.set_aux_label_stats(labels, np.zeros(50, bool))


def test_off_trains_exactly_as_the_paper_policies(episode):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name, mods in ABLATIONS.items():
            for off in (None, {"enabled": False, "weight": 0.1}):
                torch.manual_seed(0)
                p = DiffusionPolicy(mods, aux_target=off, **TINY)
                p.set_normalizer(Normalizer().fit(episode))
                assert p.aux_head is None
                torch.manual_seed(7)
                loss = p.train().compute_loss(_batch(episode))
                assert loss.item() == pytest.approx(GOLDEN_LOSS[name], rel=1e-6, abs=0), name
    finally:
        torch.set_num_threads(threads)


def test_smoke_train_with_aux_target_logs_it_and_the_export_runs_without_it(tmp_path):
    data = tmp_path / "data" / "demos.zarr"
    collect_demos(data, 3, env=TARGET_ENV, agent={"_target_": "_trace_env.CountingAgent"}, workers=1,
                  progress=False)
    run = tmp_path / "run"
    overrides = ["+ablation=wrench_tactile", "scale=test", f"task.dataset_path={data}", "task.n_demos=3",
                 "task.env._target_=_trace_env.TargetTraceEnv", "+task.env.success_every=1",
                 "+task.env.success_step=24", "+task.env.max_steps=30",
                 "task.agent._target_=_trace_env.CountingAgent", "policy.aux_target.enabled=true",
                 "training.num_epochs=1", "training.max_steps_per_epoch=2", "data.batch_size=4",
                 "data.val_fraction=0.34", "training.val_max_batches=1", "logging.progress_bar=false",
                 f"run_dir={run}"]
    train(compose_train_config(overrides))
    hist = json.loads((run / "summary.json").read_text())["history"][-1]
    for k in ("train_aux_loss", "val_aux_loss", "val_diffusion_loss"):
        assert np.isfinite(hist[k]) and hist[k] > 0, k
    total = hist["val_diffusion_loss"] + 0.1 * hist["val_aux_loss"]
    assert hist["val_loss"] == pytest.approx(total, rel=1e-5)
    assert cache_path(data).exists()
    # the label transform is fitted on the training episodes' valid labels (standardize: default)
    c = validate_config(compose_train_config(overrides))
    with ReplayBuffer.open(data) as buf:
        train_eps, _ = split_train_val(select_episodes(buf, c), c)
        lab = load_or_compute_labels(buf, dict(c.task.env))
        rows = np.concatenate([np.arange(buf.episode_starts[e], buf.episode_ends[e]) for e in train_eps])
    kept = lab[AUX_TARGET_KEY][rows][lab[AUX_VALID_KEY][rows]]
    fitted = forcediff.load_policy(run / "checkpoints" / "best")
    np.testing.assert_allclose(fitted.aux_center.numpy(), kept.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(fitted.aux_scale.numpy(), np.maximum(kept.std(axis=0, ddof=1), 1e-3),
                               rtol=1e-5)
    # the export and the checkpoint load with the head; inference never uses it
    policy = forcediff.load_policy(run / "checkpoints" / "best")
    assert policy.aux_head is not None
    obs = {k: v[:1] for k, v in _batch(synthetic_episode(64, seed=3)).items() if k in OBS_KEYS}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for prm in policy.aux_head.parameters():
            prm.add_(1.0)
    assert torch.equal(a, policy.predict_action(obs, generator=torch.Generator().manual_seed(0)))
    assert forcediff.load_policy(run / "checkpoints" / "latest.pt").aux_head is not None
    with pytest.raises(ConfigError, match="aux_target"):
        train(compose_train_config(["+ablation=wrench_tactile", "scale=test", "task=real_cabinet",
                                    f"task.dataset_path={data}", "policy.aux_target.enabled=true",
                                    f"run_dir={tmp_path / 'real'}"]))
