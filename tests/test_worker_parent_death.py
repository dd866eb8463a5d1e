"""Workers of forcediff.workers.process_pool end when their parent process is killed."""

import os
import signal
import subprocess
import sys
import time

import pytest

PARENT = r"""
import os, sys, time
from forcediff.workers import process_pool

def init():
    pass

if __name__ == "__main__":
    with process_pool(1, init) as pool:
        print(pool.submit(os.getpid).result(), flush=True)
        time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:       # a zombie counts as gone
        return f.read().split(")")[-1].split()[0] != "Z"


def kill_and_wait_for_worker(proc: subprocess.Popen, worker: int, timeout_s: float = 20.0) -> bool:
    """SIGKILL the pool's process ``proc`` (no cleanup code of it runs) and wait up to
    ``timeout_s`` for ``worker`` to end; returns whether it did."""
    assert _alive(worker)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.monotonic() + timeout_s
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    return not _alive(worker)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux-only")
def test_a_killed_parent_takes_its_workers_with_it(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert kill_and_wait_for_worker(proc, int(proc.stdout.readline()))
    finally:
        proc.kill()
