"""Where jobs run: the process pool shared by demonstration collection
(:mod:`forcediff.collect`) and evaluation (:mod:`forcediff.workspace.evaluate`), its worker
count and per-worker thread setting, and the one device choice (``auto``) of training,
evaluation and deployment.

Workers are spawned (never forked: MuJoCo, OpenGL and torch threads do not survive a fork)
and each builds its own environment and agent in its initialiser from plain specs.
"""

from __future__ import annotations

import atexit
import functools
import multiprocessing as mp
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable


def resolve_workers(workers: int | str | None, error: type[Exception] = ValueError) -> int:
    """Worker processes for ``workers``: ``auto`` / None = one per core; an int >= 0 (0 and 1
    both mean: run in this process). Returns at least 1; a negative count raises ``error``."""
    if workers in (None, "auto"):
        return max(1, os.cpu_count() or 1)
    w = int(workers)
    if w < 0:
        raise error(f"workers must be >= 0 or 'auto', got {workers}")
    return max(1, w)


def set_worker_threads(threads: int) -> None:
    """Limit a worker's math libraries to ``threads`` threads (OpenMP for those not started
    yet, torch's intra-op pool now), so several workers share the cores instead of fighting."""
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    try:
        import torch
    except ImportError:  # pragma: no cover - collection without torch
        return
    torch.set_num_threads(threads)


def process_pool(n_workers: int, initializer: Callable[..., None], initargs: tuple = ()
                 ) -> ProcessPoolExecutor:
    """A pool of ``n_workers`` spawned processes, each set up by ``initializer(*initargs)``.
    On Linux every worker ends when its parent process dies, however it dies (a killed
    ``eval.py`` leaves no worker writing records behind it)."""
    return ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn"),
                               initializer=functools.partial(_die_with_parent_then, os.getpid(), initializer),
                               initargs=initargs)


def _die_with_parent_then(parent: int, initializer: Callable[..., None], *initargs) -> None:
    die_with_parent(parent)
    atexit.register(exit_without_teardown)   # registered first: runs after torch's own hooks
    initializer(*initargs)


def exit_without_teardown() -> None:
    """The last exit hook of a pool worker: flush stdio and leave without the interpreter's
    teardown (with torch loaded it takes ≈ 1 s, and the pool's shutdown waits for it).

    By then the worker's results are delivered: multiprocessing flushes its queues when the
    worker's main function returns, before any exit hook runs."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed stream: nothing to flush
            pass
    os._exit(0)


def die_with_parent(parent: int) -> bool:
    """Ask the kernel to send this process SIGTERM when its parent dies (Linux
    ``prctl(PR_SET_PDEATHSIG)``); if the parent (pid ``parent``, the process that made the pool)
    is already gone, end now. Returns whether the request was made (False on other systems,
    where it is a no-op)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() != parent:   # the parent died before the request
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def spawn_context() -> Any:
    """The multiprocessing context of :func:`process_pool` (for its queues and shared values)."""
    return mp.get_context("spawn")


def resolve_device(name: str = "auto", local_rank: int = 0):
    """A ``torch.device`` for ``name``: ``auto`` = CUDA (``local_rank``'s GPU) when present,
    else CPU; ``cuda`` = ``local_rank``'s GPU; other names (``cpu``, ``cuda:1``) as given.

    Raises:
        RuntimeError: a CUDA device is asked for but CUDA is not available.
    """
    import torch

    name = str(name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device={name} but CUDA is not available; use device=cpu")
    if name == "cuda":
        return torch.device("cuda", local_rank)
    return torch.device(name)
