"""The worker server: pools fork ready workers from it, with the same results as spawned ones,
and a killed parent still takes its workers with it."""

import os
import subprocess
import sys

import numpy as np
import pytest
from test_eval_driver import ScriptedEnv, _job
from test_worker_parent_death import kill_and_wait_for_worker

from forcediff.analysis.records import read_records
from forcediff.workers import pools_use_worker_server, process_pool, start_worker_server
from forcediff.workspace.evaluate import evaluate

PARENT = r"""
import os, sys, time
from forcediff.workers import process_pool, start_worker_server

def init():
    pass

def report():
    return os.getpid(), os.getppid(), "torch" in sys.modules, "forcediff.sim" in sys.modules

if __name__ == "__main__":
    assert start_worker_server()
    with process_pool(1, init) as pool:
        pid, ppid, torch_loaded, sim_loaded = pool.submit(report).result()
        print(pid, ppid == os.getpid(), torch_loaded, sim_loaded, flush=True)
        time.sleep(600)
"""


@pytest.fixture()
def parent_script(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    return script


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forkserver + PR_SET_PDEATHSIG: Linux")
def test_server_workers_come_preloaded_and_die_with_the_process_that_made_the_pool(parent_script):
    proc = subprocess.Popen([sys.executable, str(parent_script)], stdout=subprocess.PIPE, text=True)
    try:
        pid, child_of_main, torch_loaded, sim_loaded = proc.stdout.readline().split()
        # forked by the server, not by the pool's process, with torch and the simulator imported
        assert (child_of_main, torch_loaded, sim_loaded) == ("False", "True", "True")
        assert kill_and_wait_for_worker(proc, int(pid))
    finally:
        proc.kill()


def test_evaluation_through_the_server_gives_the_records_of_spawned_workers(tmp_path):
    kw = dict(env=ScriptedEnv, workers=2, max_steps=20, n_videos=0, progress=False, figures=False)
    spawned = evaluate([_job(tmp_path / "a")], 3, tmp_path / "a", **kw)
    assert start_worker_server()
    try:
        assert pools_use_worker_server(True) is True
        pool = process_pool(1, os.getpid)   # an initializer that needs no arguments
        assert pool._mp_context.get_start_method() == "forkserver"
        pool.shutdown()
        served = evaluate([_job(tmp_path / "b")], 3, tmp_path / "b", **kw)
    finally:
        pools_use_worker_server(False)   # the rest of the suite spawns, as before
    ra, rb = read_records(tmp_path / "a" / "wrench_tactile"), read_records(tmp_path / "b" / "wrench_tactile")
    assert len(ra) == len(rb) == 3
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.tcp_pos, y.tcp_pos)
        assert x.outcome == y.outcome
    assert spawned["wrench_tactile"]["n"] == served["wrench_tactile"]["n"] == 3
