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


def test_pool_workers_deliver_every_result_and_exit_quickly():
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
    assert shutdown_s < 5.0, f"workers took {shutdown_s:.1f} s to exit"
