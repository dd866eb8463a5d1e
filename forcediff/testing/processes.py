"""Second processes for tests and the reliability cases: a forked child that reports to the
parent one byte at a time, a child killed with SIGKILL the moment it says so (for instance in
the middle of an atomic save), and a small tmpfs (a file system that can be filled or turned
read-only)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path

CHILD_WAIT_S: float = 10.0
"""How long leaving :func:`child` waits for the child to exit before it kills it (s)."""


@contextlib.contextmanager
def child(fn, *args):
    """Run ``fn(*args, send)`` in a forked process (``send(b)`` writes bytes to the parent).

    Yields ``(recv, status)``: ``recv()`` reads one byte from the child (``b""`` once it is
    gone); ``status["exit"]``, set on leaving the block, is the child's exit code: 0 when ``fn``
    returned, 1 when it raised, -1 when it was killed. On leaving, the child gets
    :data:`CHILD_WAIT_S` to exit, then SIGKILL."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        code = 1
        try:
            fn(*args, lambda b: os.write(w, b))
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    status: dict[str, int] = {}
    try:
        yield (lambda: os.read(r, 1)), status
    finally:
        os.close(r)
        deadline = time.monotonic() + CHILD_WAIT_S
        while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        if done[0] == 0:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            done = os.waitpid(pid, 0)
        st = done[1]
        status["exit"] = os.WEXITSTATUS(st) if os.WIFEXITED(st) else -1


def fork_and_kill(target, *args) -> bytes:
    """Run ``target(*args, wfd)`` in a forked process, wait for the first byte it writes to the
    file descriptor ``wfd``, then SIGKILL it (a crash at exactly that moment) and return the
    byte (``b""`` when the child closed ``wfd`` without writing).

    ``target`` should write its byte and then wait (sleep) to be killed; the child never
    returns into the caller's code. Raises RuntimeError when the child was gone before the
    kill (it exited instead of waiting), since then no crash was simulated."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(r)
            target(*args, w)
        finally:
            os._exit(1)
    os.close(w)
    msg = os.read(r, 1)
    os.close(r)
    os.kill(pid, signal.SIGKILL)
    _, st = os.waitpid(pid, 0)
    if not (os.WIFSIGNALED(st) and os.WTERMSIG(st) == signal.SIGKILL):
        raise RuntimeError(f"the forked child exited (status {st}) before it was killed")
    return msg


KILL_WAIT_S: float = 120.0
"""How long a child waiting to be killed sleeps before it exits by itself (s)."""


def killed_at_replace(fn, under: Path, k: int, wfd: int) -> None:
    """In a forked child (a ``target`` of :func:`fork_and_kill`): call ``fn()`` with
    ``os.replace`` wrapped so that its ``k``-th replacement of a file below ``under`` (1-based)
    is never made: the child writes ``b"k"`` to ``wfd`` and waits to be killed instead, a crash
    in the middle of an atomic save. When ``fn`` returns before that, writes ``b"d"`` and
    waits. Never returns (exits after :data:`KILL_WAIT_S`)."""
    real, count = os.replace, [0]

    def replace(src, dst, *a, **kw):
        if str(dst).startswith(str(under)):
            count[0] += 1
            if count[0] == k:
                os.write(wfd, b"k")
                time.sleep(KILL_WAIT_S)
        return real(src, dst, *a, **kw)

    try:
        os.replace = replace
        fn()
        os.write(wfd, b"d")
        time.sleep(KILL_WAIT_S)
    finally:
        os._exit(1)


@contextlib.contextmanager
def tmpfs(where: Path, size: str):
    """Mount a tmpfs of ``size`` (``"4m"``) at ``where`` (created) for the block and unmount it
    after; yields the mount point, or None when this machine cannot mount one (not root, no
    mount privilege)."""
    where.mkdir(parents=True, exist_ok=True)
    ok = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True).returncode == 0
    try:
        yield where if ok else None
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(where)], check=False)
