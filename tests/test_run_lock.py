"""One training per run directory, and no trainer left running after its study is killed:
the run dir's lock refuses a second training (in this process or another) and is free again
once the first ends; train() on a busy run dir stops before it writes anything; a study
stage killed with SIGTERM stops the train.py / eval.py it was running, and one killed with
SIGKILL takes it along too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import compose_train_config

from forcediff.workspace.run_lock import LOCK_FILE, RunDirBusy, run_dir_lock

ROOT = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait_for(path: Path, timeout: float = 60.0) -> str:
    t0 = time.monotonic()
    while not (path.is_file() and path.read_text().strip()):
        assert time.monotonic() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.05)
    return path.read_text().strip()


def test_lock_refuses_a_second_holder_and_names_the_first(tmp_path):
    with run_dir_lock(tmp_path) as path:
        assert path == tmp_path / LOCK_FILE and path.read_text().split()[0] == str(os.getpid())
        with pytest.raises(RunDirBusy, match=f"process {os.getpid()} on "):
            with run_dir_lock(tmp_path):
                pass
        other = subprocess.run(
            [sys.executable, "-c", "import sys; from forcediff.workspace.run_lock import run_dir_lock\n"
             f"with run_dir_lock({str(tmp_path)!r}): sys.exit(0)"], capture_output=True, text=True)
        assert other.returncode == 1 and "RunDirBusy" in other.stderr, other.stderr[-2000:]
    with run_dir_lock(tmp_path):          # released when the holder's block ends
        pass


def test_a_killed_holder_releases_the_lock(tmp_path):
    ready = tmp_path / "ready"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time; from forcediff.workspace.run_lock import run_dir_lock\n"
         f"with run_dir_lock({str(tmp_path)!r}):\n"
         f"    open({str(ready)!r}, 'w').write('1'); time.sleep(120)"])
    try:
        _wait_for(ready)
        with pytest.raises(RunDirBusy, match=f"process {holder.pid} on "):
            with run_dir_lock(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()
    with run_dir_lock(tmp_path):          # the kernel dropped the dead holder's lock
        pass


def test_train_on_a_busy_run_dir_stops_before_writing(tmp_path):
    from forcediff.workspace.train import train

    run = tmp_path / "run"
    run.mkdir()
    cfg = compose_train_config(["+ablation=baseline", "scale=test", f"run_dir={run}",
                                f"task.dataset_path={tmp_path / 'never.zarr'}"])
    with run_dir_lock(run):
        with pytest.raises(RunDirBusy, match="being trained by"):
            train(cfg)
    assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]
    assert not (tmp_path / "never.zarr").exists()       # nothing collected either


def test_a_study_stage_killed_by_sigterm_stops_its_child(tmp_path):
    pid_file = tmp_path / "child.pid"
    child = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    study = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pathlib import Path; from forcediff.study.log import Log\n"
         f"Log(Path({str(tmp_path / 'out')!r}), cwd=Path({str(tmp_path)!r})).run("
         f"'train:baseline', [sys.executable, '-c', {child!r}])"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pid = int(_wait_for(pid_file))
    assert _alive(pid)
    study.send_signal(signal.SIGTERM)
    _, err = study.communicate(timeout=30)
    assert study.returncode == 128 + signal.SIGTERM, err[-2000:]
    t0 = time.monotonic()
    while _alive(pid) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert not _alive(pid), "the study's child outlived it"


def test_a_command_of_a_study_killed_by_sigkill_ends_with_it(tmp_path):
    """No signal handler runs on SIGKILL: the command's own parent-death signal ends it (the
    study sets FORCEDIFF_DIE_WITH_PARENT for the commands it runs; the forcediff commands' user-
    error wrapper asks the kernel for the signal)."""
    pid_file = tmp_path / "child.pid"
    child = ("import os, time\nfrom forcediff.cli import exit_on_user_error\n@exit_on_user_error\n"
             f"def main():\n    open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
             "    time.sleep(120)\nmain()")
    study = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pathlib import Path; from forcediff.study.log import Log\n"
         f"Log(Path({str(tmp_path / 'out')!r}), cwd=Path({str(tmp_path)!r})).run("
         f"'evaluate:baseline', [sys.executable, '-c', {child!r}])"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pid = int(_wait_for(pid_file))
    study.kill()
    study.wait(timeout=30)
    t0 = time.monotonic()
    while _alive(pid) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    alive = _alive(pid)
    if alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, "the study's command outlived a SIGKILL of the study"
