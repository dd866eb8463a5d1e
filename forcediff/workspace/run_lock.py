"""One training at a time per run directory.

Two trainers writing the same run directory overwrite each other's checkpoints and history:
a study rerun while the trainer of its killed predecessor is still alive, or two shells
resuming the same run. The first training to start holds ``<run_dir>/train.lock`` (an
``flock(2)`` lock, which the kernel releases when the process ends, however it ends) and
writes its process id and host into it; a second one fails at once with :class:`RunDirBusy`
naming them. On a file system without ``flock`` the lock is skipped.
"""

from __future__ import annotations

import fcntl
import os
import socket
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

LOCK_FILE = "train.lock"
"""The lock file's name inside a run directory."""


class RunDirBusy(RuntimeError):
    """Another training holds the run directory's lock."""


def holder(path: Path) -> str:
    """Who holds (or last held) the lock file ``path``: ``"process PID on HOST"``, or
    ``"another process"`` when the file says nothing readable."""
    try:
        pid, host = path.read_text().split()[:2]
        return f"process {int(pid)} on {host}"
    except (OSError, ValueError):
        return "another process"


@contextmanager
def run_dir_lock(run_dir: Path) -> Iterator[Path]:
    """Hold ``run_dir/train.lock`` for the ``with`` block (yields the lock file's path).

    Raises RunDirBusy when another process holds it."""
    path = Path(run_dir) / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise RunDirBusy(
            f"run dir {run_dir} is being trained by {holder(path)}: two trainings in one run dir "
            "would overwrite each other's checkpoints. Wait for it to end, or stop it "
            "(then resume=true goes on from its last checkpoint)") from None
    except OSError:          # a file system without flock: no lock
        os.close(fd)
        yield path
        return
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        yield path
    finally:
        os.close(fd)         # releases the lock
