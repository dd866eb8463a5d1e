"""Storage that refuses a replay buffer's writes: a read-only file system (a buffer on
read-only media, opened for appending or created there) and a full disk while appending (a
real 4 MiB tmpfs filled up, and ``ENOSPC`` raised before each of the files one append writes:
chunks, array ``zarr.json``, records, ends).

*Refused cleanly*: one ``ReplayBufferError`` naming the buffer and the OS error (``Read-only
file system (EROFS)``, ``No space left on device (ENOSPC)``); for a full disk it says that the
episode was not committed and the committed ones are intact — and they are: they read back
exactly, and the same writer appends once there is room again. Reading a read-only buffer
works. The tmpfs cases need root (mount); elsewhere they run the store-level simulation only.
*Data lost*: a committed episode gone or changed, or a writer that cannot go on.
"""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import KEYS, LENGTHS, build, episode, intact  # noqa: E402

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError  # noqa: E402
from forcediff.testing.faults import zarr_writes  # noqa: E402
from forcediff.testing.processes import tmpfs  # noqa: E402

CLASS_NAME = "buffer storage full or read-only"


def _read_only() -> str:
    with tempfile.TemporaryDirectory() as tmp, tmpfs(Path(tmp) / "ro", "8m") as mnt:
        if mnt is None:
            return _simulated(1, errno.EROFS)()
        path = build(mnt / "b.zarr")
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        try:
            ReplayBuffer.open(path, mode="a")
        except ReplayBufferError as e:
            if "(EROFS)" not in str(e):
                raise AssertionError(str(e)) from e
        else:
            return "lost"
        try:
            ReplayBuffer.create(mnt / "new.zarr")
        except ReplayBufferError as e:
            if "(EROFS)" not in str(e):
                raise AssertionError(str(e)) from e
        else:
            return "lost"
        return "fine" if intact(path, len(LENGTHS)) else "lost"


def _disk_full() -> str:
    with tempfile.TemporaryDirectory() as tmp, tmpfs(Path(tmp) / "full", "4m") as mnt:
        if mnt is None:
            return _simulated(3, errno.ENOSPC)()
        path = build(mnt / "b.zarr")
        filler = mnt / "filler"
        with open(filler, "wb") as f:  # leave ~40 kB: a few episodes' chunks
            f.write(b"\0" * max(0, shutil.disk_usage(mnt).free - 40_000))
        buf = ReplayBuffer.open(path, mode="a")
        for i in range(len(LENGTHS), len(LENGTHS) + 200):
            try:
                buf.add_episode(episode(i % len(LENGTHS)), {"seed": i})
            except ReplayBufferError as e:
                if "(ENOSPC)" not in str(e) or f"the {i} committed episodes are intact" not in str(e):
                    raise AssertionError(str(e)) from e
                break
        else:
            raise AssertionError("the tmpfs never filled up")
        if not intact(path, i):
            return "lost"
        filler.unlink()
        buf.add_episode(episode(i % len(LENGTHS)), {"seed": i})
        buf.close()
        return "fine" if intact(path, i + 1) else "lost"


def _simulated(k: int, code: int):
    """``code`` raised before zarr's ``k``-th file write of one append."""
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "b.zarr")
            buf = ReplayBuffer.open(path, mode="a")
            try:
                with zarr_writes(fail_at=k, code=code):
                    buf.add_episode(episode(0), {"seed": 9})
            except ReplayBufferError as e:
                if f"({errno.errorcode[code]})" not in str(e) or "not committed" not in str(e):
                    raise AssertionError(str(e)) from e
            else:
                return "lost"
            ok = intact(path, len(LENGTHS))
            buf.add_episode(episode(0), {"seed": 9})
            buf.close()
            return "fine" if ok and intact(path, len(LENGTHS) + 1) else "lost"
    return run


def cases():
    n_writes = 2 * len(KEYS) + 3  # each key's metadata and chunk, the records, the ends' two
    return [
        ("read-only file system: append and create", _read_only),
        ("disk full (real tmpfs) while appending", _disk_full),
    ] + [(f"ENOSPC before file write {k} of an append", _simulated(k, errno.ENOSPC))
         for k in (1, 2, n_writes - 2, n_writes - 1, n_writes)] + [
        ("EROFS while appending (file system turned read-only)", _simulated(4, errno.EROFS))]
