"""Shared by the buffer case modules: a small real replay buffer on disk."""

from __future__ import annotations

from pathlib import Path

from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode

KEYS = ("tactile", "wrench", "tcp_pose", "pressure", "action")
LENGTHS = (21, 13, 30, 17, 25)
"""Episode lengths, steps: with 16-step chunks most episodes start and end mid-chunk."""
CHUNK_STEPS = 16


def episode(i: int) -> dict:
    """Episode ``i`` as :func:`build` writes it (before ``zero_wrench``)."""
    return synthetic_episode(LENGTHS[i], seed=i, keys=KEYS)


def build(path: Path, zero_wrench: tuple[int, ...] = ()) -> Path:
    """Write the buffer ``path``: episode i is :func:`episode` ``(i)`` with record
    ``{"seed": i, "outcome": "success"}``; the episodes in ``zero_wrench`` get an all-zero wrench
    (zeros are data too: their chunk must exist)."""
    buf = ReplayBuffer.create(path, keys=KEYS, chunk_steps={k: CHUNK_STEPS for k in KEYS})
    for i in range(len(LENGTHS)):
        ep = episode(i)
        if i in zero_wrench:
            ep["wrench"][:] = 0.0
        buf.add_episode(ep, {"seed": i, "outcome": "success"})
    buf.close()
    return path


def intact(path: Path, n: int) -> bool:
    """The buffer at ``path`` holds exactly ``n`` episodes, episode i's data that of
    :func:`episode` ``(i % len(LENGTHS))`` (what :func:`build` and the appending cases write)."""
    buf = ReplayBuffer.open(path)
    return buf.n_episodes == n and all(
        buf.get_episode(i)[k].tobytes() == episode(i % len(LENGTHS))[k].tobytes()
        for i in range(n) for k in KEYS)
