"""Shared by the buffer case modules: a forked second process and a small tmpfs."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path


@contextlib.contextmanager
def child(fn, *args):
    """Run ``fn(*args, send)`` in a forked process (``send(b)`` writes bytes to the parent);
    yield ``recv`` (one byte, b"" once the child is gone). On leaving, wait up to 10 s for the
    child, then SIGKILL it."""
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
    try:
        yield lambda: os.read(r, 1)
    finally:
        os.close(r)
        deadline = time.monotonic() + 10.0
        while os.waitpid(pid, os.WNOHANG)[0] == 0:
            if time.monotonic() > deadline:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                break
            time.sleep(0.01)


@contextlib.contextmanager
def tmpfs(where: Path, size: str):
    """Mount a tmpfs of ``size`` at ``where`` (created); yields None when this machine cannot
    (not root, no mount privilege)."""
    where.mkdir(parents=True, exist_ok=True)
    ok = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True).returncode == 0
    try:
        yield where if ok else None
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(where)], check=False)
