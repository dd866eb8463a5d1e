"""A writer process for tests of readers during appends: it appends episodes to a replay buffer
until the parent tells it to stop."""

from __future__ import annotations

import os

from forcediff.data.replay_buffer import ReplayBuffer

MAX_APPENDS: int = 2000
"""The most episodes :func:`append_until_told` appends (a stop that never comes)."""


def append_until_told(path, make, stop_fd: int, send) -> None:
    """Open the buffer at ``path`` for appending, send ``b"o"``, then append ``make(i)`` (an
    ``(episode, meta)`` pair; ``i`` the new episode's index) until a byte arrives on
    ``stop_fd`` (or :data:`MAX_APPENDS` episodes), close the buffer and send ``b"d"``.

    Made to run in :func:`forcediff.testing.processes.child` (``send``)."""
    os.set_blocking(stop_fd, False)
    buf = ReplayBuffer.open(path, mode="a")
    send(b"o")
    for i in range(buf.n_episodes, MAX_APPENDS):
        buf.add_episode(*make(i))
        try:
            if os.read(stop_fd, 1):
                break
        except BlockingIOError:
            pass
    buf.close()
    send(b"d")
