"""Where jobs run: the process pool shared by demonstration collection
(:mod:`forcediff.collect`) and evaluation (:mod:`forcediff.workspace.evaluate`), its worker
count and per-worker thread setting, and the one device choice (``auto``) of training,
evaluation and deployment.

Workers never fork from the process that makes the pool (MuJoCo's OpenGL contexts and torch's
threads do not survive a fork): they are spawned, a fresh interpreter each, or — once
:func:`start_worker_server` has run — forked from a *worker server*, a fresh interpreter that
imported torch, MuJoCo and forcediff ahead of time and has started no thread and opened no GL
context (multiprocessing's ``forkserver``). Each worker builds its own environment and agent in
its initialiser from plain specs.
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


WORKER_PRELOAD: tuple[str, ...] = ("torch", "forcediff.workspace.evaluate", "forcediff.sim",
                                    "forcediff.agents", "forcediff.model.policy", "forcediff.collect")
"""What the worker server imports before it forks workers: everything an evaluation or
collection worker imports (torch alone takes ≈ 2 s)."""


_SERVER: dict[str, bool] = {"started": False, "running": False}
"""started: the server runs; running: pools fork from it (see :func:`pools_use_worker_server`)."""


def start_worker_server(preload: tuple[str, ...] = WORKER_PRELOAD) -> bool:
    """Start the worker server now and let it import ``preload`` in the background; from then on
    :func:`process_pool` forks its workers from it, with nothing left to import. Call it first
    thing (``eval.py`` does, before its own imports): the server's imports then overlap the
    caller's start-up on another core. Returns False (pools keep spawning) where forkserver is
    unavailable (not POSIX)."""
    if "forkserver" not in mp.get_all_start_methods():
        return False
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    forkserver.ensure_running()
    _SERVER["running"] = _SERVER["started"] = True
    return True


def pools_use_worker_server(on: bool) -> bool:
    """Whether :func:`process_pool` forks from the worker server (True: once it is started)
    or spawns (False: as before the server existed, e.g. a benchmark's reference run).
    Returns the previous setting."""
    previous = _SERVER["running"]
    _SERVER["running"] = bool(on) and _SERVER["started"]
    return previous


def worker_context() -> Any:
    """The multiprocessing context of :func:`process_pool` (for its queues and shared values):
    forkserver once :func:`start_worker_server` has run, else spawn."""
    return mp.get_context("forkserver" if _SERVER["running"] else "spawn")


def process_pool(n_workers: int, initializer: Callable[..., None], initargs: tuple = ()
                 ) -> ProcessPoolExecutor:
    """A pool of ``n_workers`` processes (spawned, or forked from the worker server), each set
    up by ``initializer(*initargs)``. On Linux every worker ends when the process that made the
    pool dies, however it dies (a killed ``eval.py`` leaves no worker writing records behind
    it)."""
    return ProcessPoolExecutor(n_workers, mp_context=worker_context(),
                               initializer=functools.partial(_die_with_parent_then, os.getpid(), initializer),
                               initargs=initargs)


def _die_with_parent_then(parent: int, initializer: Callable[..., None], *initargs) -> None:
    _release_worker_server()
    die_with_parent(parent)
    atexit.register(exit_without_teardown)   # registered first: runs after torch's own hooks
    initializer(*initargs)


def _release_worker_server() -> None:
    """In a worker forked by the worker server: close the descriptor that keeps the server
    alive (multiprocessing hands every forked child one, so the server outlives the process that
    started it while children run). Without it the server exits when that process dies, and its
    workers then get their parent-death signal; with it, server and workers would wait on each
    other forever. Workers start no processes of their own, so they never need the server."""
    from multiprocessing import forkserver

    server = forkserver._forkserver
    fd = getattr(server, "_forkserver_alive_fd", None)   # set only in the server's children
    if fd is not None:
        try:
            os.close(fd)
        except OSError:
            pass
        server._forkserver_alive_fd = None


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
    ``prctl(PR_SET_PDEATHSIG)``); if the process that made the pool (pid ``parent``) is already
    gone, end now. A worker forked by the worker server has that server as its parent, and the
    server exits as soon as the process that started it dies, so the signal follows all the
    same. Returns whether the request was made (False on other systems, where it is a no-op)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() == 1 or not _alive(parent):   # gone before the request
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # exists, owned by someone else
        return True
    return True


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
