"""The locks of a replay buffer directory: one appending writer, and commits no reader sees half of.

Two lock files live in the buffer's directory. Both are ``flock(2)`` locks, which the kernel
releases when their holder dies, so a killed writer never leaves a buffer locked:

``.writer.lock``
    held exclusively by the one writer for as long as it has the buffer open for appending
    (``ReplayBuffer.open(path, "a")`` or ``ReplayBuffer.create``): a second writer, in this
    process or another, is refused, and so is ``create(path, overwrite=True)``.
``.commit.lock``
    held exclusively by the writer while it writes a commit (an episode's record and end, the
    repair of a torn tail, a create), and shared by a reader while it reads the metadata, so a
    reader sees each commit whole or not at all. A reader that cannot take it (no such file:
    no writer of this format ever appended; a file system without ``flock``) reads without it
    and re-reads until two reads agree (``ReplayBuffer.open``).

A forked child inherits the writer's lock file descriptors; it may not append through them
(``ReplayBuffer.add_episode`` refuses), and closing its copy never unlocks the parent's lock.
A pickled copy (a buffer sent to a spawned worker) carries no descriptor at all.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import time
from pathlib import Path
from typing import Iterator

WRITER_LOCK = ".writer.lock"
COMMIT_LOCK = ".commit.lock"
LOCK_FILES: tuple[str, ...] = (WRITER_LOCK, COMMIT_LOCK)
READER_LOCK_WAIT_S: float = 10.0
"""How long a reader waits for a writer's commit before it reads without the lock, s (a
commit takes milliseconds; only a stopped writer holds it longer)."""


def os_reason(e: OSError) -> str:
    """One line for an OS error: its text and errno name, e.g. ``No space left on device (ENOSPC)``."""
    name = errno.errorcode.get(e.errno, "") if e.errno is not None else ""
    return f"{e.strerror or e}" + (f" ({name})" if name else "")


class WriterLocks:
    """The writer's side: the writer lock, held from construction to :meth:`release`, and the
    commit lock, taken around each commit with :meth:`commit`.

    Args:
        path: the buffer directory (must exist).
        error: the exception class raised when the lock is held elsewhere or the directory
            cannot be written (read-only file system, no permission).
    """

    def __init__(self, path: Path, error: type[Exception]):
        self.path = Path(path)
        self.pid = os.getpid()
        self.writer_fd: int | None = None
        self.commit_fd: int | None = None
        try:
            self.writer_fd = os.open(self.path / WRITER_LOCK, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(self.writer_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as e:
                raise error(f"{self.path} is open for appending by another writer (another "
                            f"process, or another ReplayBuffer of this one); close it first") from e
            self.commit_fd = os.open(self.path / COMMIT_LOCK, os.O_CREAT | os.O_RDWR, 0o644)
        except OSError as e:
            self._close_fds()
            raise error(f"{self.path}: cannot open for appending: {os_reason(e)}; "
                        f"ReplayBuffer.open(path, mode='r') reads it") from e
        except BaseException:
            self._close_fds()
            raise

    def __getstate__(self) -> dict:
        """A pickled copy (a buffer sent to a worker process) holds no descriptor: its numbers
        would name unrelated files there."""
        return {**self.__dict__, "writer_fd": None, "commit_fd": None}

    @property
    def held(self) -> bool:
        """This process holds the writer lock (not released, not a forked child's copy)."""
        return self.writer_fd is not None and self.pid == os.getpid()

    @contextlib.contextmanager
    def commit(self) -> Iterator[None]:
        """Hold the commit lock exclusively for the block (readers wait for it)."""
        fcntl.flock(self.commit_fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(self.commit_fd, fcntl.LOCK_UN)

    def release(self) -> None:
        """Unlock and close. In a forked child only its copies of the descriptors are closed:
        the lock belongs to the parent, which still holds it."""
        if self.pid == os.getpid():
            for fd in (self.commit_fd, self.writer_fd):
                if fd is not None:
                    fcntl.flock(fd, fcntl.LOCK_UN)
        self._close_fds()

    def _close_fds(self) -> None:
        for name in ("commit_fd", "writer_fd"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)


@contextlib.contextmanager
def shared_commit_lock(path: Path, wait_s: float = READER_LOCK_WAIT_S) -> Iterator[bool]:
    """A reader's side: hold the commit lock shared for the block; yields whether it is held
    (False: no lock file, it cannot be opened, or a writer kept it past ``wait_s``)."""
    try:
        fd = os.open(Path(path) / COMMIT_LOCK, os.O_RDONLY)
    except OSError:
        yield False
        return
    try:
        deadline = time.monotonic() + wait_s
        held = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                held = True
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.001)
            except OSError:  # a file system without flock
                break
        yield held
    finally:
        os.close(fd)  # releases the shared lock
