"""Shared by the benchmarks: random raw schema inputs of the policy benchmarks
(bench_policy.py, bench_train_step.py) and the synthetic camera buffer of the data benchmarks
(bench_data.py, bench_train_step.py)."""

from __future__ import annotations

import numpy as np
import torch

from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode
from forcediff.schema import ALL_FIELDS

CAMERA, N_OBS, HORIZON = 128, 2, 16
"""Camera side (px), observation steps and action horizon of the benchmarked policies."""


def raw_obs(b: int, t: int) -> dict:
    """Random raw schema observations (B, t, ...)."""
    return {"camera": torch.randint(0, 256, (b, t, CAMERA, CAMERA, 3), dtype=torch.uint8),
            "tactile": torch.randn(b, t, 2, 49, 3),
            "wrench": torch.randn(b, t, 6) * 5,
            "tcp_pose": torch.cat([torch.rand(b, t, 3) * 0.3, torch.zeros(b, t, 2),
                                   torch.full((b, t, 1), 0.1), torch.ones(b, t, 1)], dim=-1),
            "pressure": -40 * torch.rand(b, t, 1)}


def forcediff_batch(b: int) -> dict:
    """A random training batch: :func:`raw_obs` of ``N_OBS`` steps and ``HORIZON`` actions."""
    batch = raw_obs(b, N_OBS)
    batch["action"] = torch.cat([torch.rand(b, HORIZON, 3) * 0.3, torch.zeros(b, HORIZON, 2),
                                 torch.full((b, HORIZON, 2), 0.7071), torch.zeros(b, HORIZON, 1)], dim=-1)
    return batch


def camera_buffer(path, n_episodes: int, steps: int) -> ReplayBuffer:
    """A replay buffer of ``n_episodes`` synthetic episodes of ``steps`` steps with every schema
    key; the camera frames are smooth random images shifted per step (they compress like
    rendered frames)."""
    buf = ReplayBuffer.create(path)
    rng = np.random.default_rng(0)
    others = [k for k in ALL_FIELDS if k != "camera"]
    for i in range(n_episodes):
        ep = synthetic_episode(steps, seed=i, keys=others)
        base = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8).repeat(8, 0).repeat(8, 1)
        shift = np.arange(steps) % 128
        cols = (np.arange(128)[None, :] + shift[:, None]) % 128
        ep["camera"] = base[:, cols].transpose(1, 0, 2, 3).copy()  # (T, 128, 128, 3)
        buf.add_episode(ep, {"seed": i, "source": "synthetic"})
    return buf
