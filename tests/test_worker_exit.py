"""Pool workers leave without the interpreter's teardown, and nothing they sent is lost."""

import multiprocessing as mp
import time

from forcediff.workers import process_pool


def _init(queue):
    global _QUEUE
    _QUEUE = queue


def _send_then_return(n: int) -> int:
    import torch  # noqa: F401 - loaded, as in an evaluation worker (its teardown is the slow one)

    for i in range(n):
        _QUEUE.put(("result", i, "x" * 1000))   # through the queue's feeder thread, read as sent
    return n


def test_pool_workers_deliver_every_result_and_shut_down():
    queue = mp.get_context("spawn").Queue()
    pool = process_pool(2, _init, (queue,))
    futures = [pool.submit(_send_then_return, 500) for _ in range(2)]
    got = [queue.get(timeout=60) for _ in range(1000)]   # read as evaluate() does, while they send
    assert [f.result() for f in futures] == [500, 500]
    t0 = time.perf_counter()
    pool.shutdown(wait=True)
    shutdown_s = time.perf_counter() - t0
    assert sorted(i for _, i, _ in got) == sorted(list(range(500)) * 2)
    assert queue.empty()
    assert shutdown_s < 5.0, f"workers took {shutdown_s:.1f} s to exit"   # a hung exit, not speed


def test_exit_without_teardown_skips_the_exit_work_registered_before_it():
    """Exit hooks run last-registered first: the pool registers this one before the worker's
    initialiser, so hooks registered earlier (and the interpreter's teardown) never run, while
    what was printed still reaches the parent."""
    import subprocess
    import sys

    code = ("import atexit\n"
            "atexit.register(lambda: print('teardown ran', flush=True))\n"
            "from forcediff.workers import exit_without_teardown\n"
            "atexit.register(exit_without_teardown)\n"
            "print('work done')\n")   # left in the buffer: the hook must flush it
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert out.stdout.splitlines() == ["work done"]
