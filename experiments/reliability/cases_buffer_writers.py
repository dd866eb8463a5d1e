"""Writers that could bypass the replay buffer's writer lock: a buffer written to after
``close()``, ``ReplayBuffer.create(path, overwrite=True)`` while another process appends, a
forked child appending through (or closing) its parent's buffer, an overwrite aimed at a
directory that is not a buffer.

*Refused cleanly*: the write raises ``ReplayBufferError`` saying why (closed; open for
appending by another writer; opened by another process; not a replay buffer), the other
writer's episodes are all there, and the buffer opens. An overwrite keeps and holds the lock
files (zarr's own overwrite deleted them, so a second writer could lock a fresh file). A
forked child's ``close()`` leaves the parent's lock held. *Data lost*: an episode vanished
(5 of 10, once, after ``close()`` beside a second writer), the buffer no longer opens, or a
second writer got in.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import KEYS, LENGTHS, build, episode, intact  # noqa: E402

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError  # noqa: E402
from forcediff.testing.processes import child  # noqa: E402

CLASS_NAME = "buffer writers and the lock"


def _hold_and_append(path, send):
    buf = ReplayBuffer.open(path, mode="a")
    send(b"o")
    time.sleep(0.3)
    for i in range(buf.n_episodes, buf.n_episodes + 5):
        buf.add_episode(episode(i % len(LENGTHS)), {"seed": i})
    buf.close()
    send(b"d")


def _refused(fn) -> bool:
    try:
        fn()
    except ReplayBufferError:
        return True
    return False


def _closed_beside_a_writer() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = build(Path(tmp) / "b.zarr")
        first = ReplayBuffer.open(path, mode="a")
        first.close()
        with child(_hold_and_append, path) as (recv, _):
            recv()
            refused = all(_refused(lambda: first.add_episode(episode(0), {"seed": 0})) for _ in range(5))
            recv()
        return "fine" if refused and intact(path, len(LENGTHS) + 5) else "lost"


def _overwrite_beside_a_writer() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = build(Path(tmp) / "b.zarr")
        with child(_hold_and_append, path) as (recv, _):
            recv()
            refused = _refused(lambda: ReplayBuffer.create(path, keys=KEYS, overwrite=True))
            recv()
        return "fine" if refused and intact(path, len(LENGTHS) + 5) else "lost"


def _second_writer_during_overwrite() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = build(Path(tmp) / "b.zarr")
        fresh = ReplayBuffer.create(path, keys=KEYS, overwrite=True)

        def second(p, send):
            send(b"r" if _refused(lambda: ReplayBuffer.open(p, mode="a")) else b"x")

        with child(second, path) as (recv, _):
            got = recv()
        fresh.close()
        return "fine" if got == b"r" else "lost"


def _forked_child(action: str):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "b.zarr")
            buf = ReplayBuffer.open(path, mode="a")

            def in_child(send):
                if action == "append":
                    send(b"r" if _refused(lambda: buf.add_episode(episode(0), {"seed": 9})) else b"x")
                buf.close()
                send(b"c")

            with child(in_child) as (recv, _):
                got = recv() if action == "append" else b"r"
                recv()

            def third(p, send):
                send(b"r" if _refused(lambda: ReplayBuffer.open(p, mode="a")) else b"x")

            with child(third, path) as (recv, _):
                locked = recv() == b"r"
            buf.close()
            return "fine" if got == b"r" and locked and intact(path, len(LENGTHS)) else "lost"
    return run


def _overwrite_other(kind: str):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "d"
            if kind == "file":
                path.write_text("mine")
            else:
                path.mkdir()
                (path / "notes.txt").write_text("mine")
            refused = _refused(lambda: ReplayBuffer.create(path, overwrite=True))
            kept = (path.read_text() if kind == "file" else (path / "notes.txt").read_text()) == "mine"
            return "fine" if refused and kept else "lost"
    return run


def _two_writers_one_process() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = build(Path(tmp) / "b.zarr")
        a = ReplayBuffer.open(path, mode="a")
        refused = _refused(lambda: ReplayBuffer.open(path, mode="a"))
        a.close()
        return "fine" if refused else "lost"


def cases():
    return [
        ("add_episode after close() beside a second writer", _closed_beside_a_writer),
        ("create(overwrite=True) while another process appends", _overwrite_beside_a_writer),
        ("a second writer while an overwrite holds the buffer", _second_writer_during_overwrite),
        ("forked child appends through the parent's buffer", _forked_child("append")),
        ("forked child closes the parent's buffer", _forked_child("close")),
        ("overwrite=True on a directory that is not a buffer", _overwrite_other("dir")),
        ("overwrite=True on a file", _overwrite_other("file")),
        ("a second writer in the same process", _two_writers_one_process),
    ]
