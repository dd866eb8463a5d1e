"""Synthetic schema episodes for tests and benchmarks (random but deterministic per seed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forcediff.schema import ACTION_QUAT, ALL_FIELDS, POSE_QUAT, yaw_to_quat


def synthetic_episode(length: int, seed: int, keys=None) -> dict[str, np.ndarray]:
    """One episode of ``length`` steps: key -> (length, *field_shape) arrays in schema dtypes.

    Values are plausible ranges (tactile ±3 N, wrench ±20 N, pressure −40..0 kPa, level
    quaternions, binary gripper); each step's content depends only on (seed, step), so any
    window can be checked against :func:`synthetic_episode` again.
    """
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for k in (keys or ALL_FIELDS):
        f = ALL_FIELDS[k]
        shape = (length, *f.shape)
        if f.dtype == np.uint8:
            out[k] = rng.integers(0, 256, shape, dtype=np.uint8)
        elif k == "tactile":
            out[k] = rng.normal(0.0, 1.0, shape).astype(np.float32)
        elif k == "wrench":
            out[k] = rng.normal(0.0, 5.0, shape).astype(np.float32)
        elif k == "pressure":
            out[k] = rng.uniform(-40.0, 0.0, shape).astype(np.float32)
        else:  # tcp_pose, action: position + level quaternion (+ gripper)
            a = rng.uniform(-0.3, 0.3, shape).astype(np.float32)
            q = yaw_to_quat(rng.uniform(-1.0, 1.0, length)).astype(np.float32)
            a[:, POSE_QUAT if k == "tcp_pose" else ACTION_QUAT] = q
            if k == "action":
                a[:, 7] = rng.random(length) < 0.5
            out[k] = a
    return out


def make_synthetic_buffer(path, n_episodes: int, length: int | tuple[int, int], seed: int = 0,
                          keys=None, chunk_steps=None):
    """Create a :class:`~forcediff.data.replay_buffer.ReplayBuffer` of synthetic episodes.

    Args:
        length: steps per episode, or (low, high) for uniform random lengths in [low, high].
    Returns:
        The buffer, open for appending.
    """
    from forcediff.data.replay_buffer import ReplayBuffer

    rng = np.random.default_rng(seed)
    buf = ReplayBuffer.create(Path(path), keys=keys, chunk_steps=chunk_steps, overwrite=True)
    for i in range(n_episodes):
        T = int(rng.integers(length[0], length[1] + 1)) if isinstance(length, tuple) else int(length)
        buf.add_episode(synthetic_episode(T, seed * 100_003 + i, keys=keys),
                        {"seed": i, "outcome": "success", "source": "synthetic", "agent": "random"})
    return buf
