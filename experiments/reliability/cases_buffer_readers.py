"""Readers that open a replay buffer while another process appends to it (a training job or
a notebook reading a buffer that collection is still filling).

*Refused cleanly* — here, handled correctly: every ``ReplayBuffer.open(path, "r")`` reads one
whole commit: its episodes and records agree and the newest episode reads back exactly. The
reader holds a shared commit lock while it reads the episode ends and records (the writer
holds it exclusively for its two commit writes), reads them in the reverse of the writer's
order, and, where it cannot take the lock (no lock file, a file system without ``flock``),
re-reads until two reads agree. Each case opens the buffer 30 times while a forked writer
appends, with every zarr node read slowed by 10 ms (as on a loaded machine, where an append
then lands inside many opens: the reader before the commit lock failed about 1 open in 8). *Data
lost*: any open that failed — it used to report
the append in flight as damage and advise restoring a healthy buffer from a copy (3 of 413
opens under load) — or read a prefix that differs from what was written.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import KEYS, LENGTHS, build, episode  # noqa: E402

from forcediff.data import buffer_state  # noqa: E402
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError  # noqa: E402
from forcediff.testing.buffers import append_until_told  # noqa: E402
from forcediff.testing.processes import child  # noqa: E402

CLASS_NAME = "buffer readers during appends"
N_OPENS = 30


def _numbered(n: int) -> tuple[dict, dict]:
    """The n-th episode the appending child adds, with its record."""
    return episode(n % len(LENGTHS)), {"seed": n, "outcome": "success"}


@contextlib.contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _slow(real):
    def slow(self, key):
        time.sleep(0.010)
        return real(self, key)
    return slow


def _opens_during_appends(without_lock: bool):
    def run() -> str:
        import zarr

        @contextlib.contextmanager
        def no_lock(path, wait_s=0.0):
            yield False

        with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "b.zarr")
            if without_lock:
                stack.enter_context(_patched(buffer_state, "shared_commit_lock", no_lock))
            stack.enter_context(_patched(zarr.Group, "__getitem__", _slow(zarr.Group.__getitem__)))
            failed = wrong = 0
            n = first = len(LENGTHS)
            stop_r, stop_w = os.pipe()
            with child(append_until_told, path, _numbered, stop_r) as (recv, _status):
                recv()
                for _ in range(N_OPENS):
                    try:
                        buf = ReplayBuffer.open(path)
                    except ReplayBufferError:
                        failed += 1
                        continue
                    n = buf.n_episodes
                    last, want = buf.get_episode(n - 1), episode((n - 1) % len(LENGTHS))
                    wrong += (buf.meta_values("seed")[first:] != list(range(first, n))
                              or any(last[k].tobytes() != want[k].tobytes() for k in KEYS))
                os.write(stop_w, b"s")
                recv()
            os.close(stop_r)
            os.close(stop_w)
            return "fine" if failed == 0 and wrong == 0 and n > first else "lost"
    return run


def cases():
    return [
        (f"{N_OPENS} opens while a process appends (commit lock)", _opens_during_appends(False)),
        (f"{N_OPENS} opens while a process appends (no lock: re-read)", _opens_during_appends(True)),
    ]
