"""Hydra's own errors end a command with one line and exit status 2, no traceback: type errors
and unknown keys (with the nearest known key), group options that do not exist, settings a
command does not have (eval's scale=...), unparsable overrides, and output folders that name a
file. Errors of the command itself keep their own handling."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from forcediff.cli import USER_ERROR_EXIT

ROOT = Path(__file__).resolve().parents[1]


def _in_process(monkeypatch, capsys, module: str, args: list[str]) -> str:
    """Run ``forcediff.cli.<module>.main`` with ``args``; returns the single stderr line."""
    import importlib

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", [f"{module}.py", *args])
    main = importlib.import_module(f"forcediff.cli.{module}")
    runner = main.main if module != "eval" else main._main   # eval's main also starts its worker server
    from forcediff.cli.hydra_errors import run_hydra_main

    with pytest.raises(SystemExit) as ex:
        if module == "eval":
            run_hydra_main(runner, "eval", "python eval.py", output_keys=("out", "hydra.run.dir"))
        else:
            runner()
    assert ex.value.code == USER_ERROR_EXIT
    err = capsys.readouterr().err
    lines = [s for s in err.splitlines() if s.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and "HYDRA_FULL_ERROR" not in err and "+" not in lines[0].split(";")[0][7:9]
    assert "HYDRA_FULL_ERROR" not in os.environ       # restored
    return lines[0]


@pytest.mark.parametrize("args, want", [
    (["training.lr=abc"],
     "error: training.lr=abc: Value 'abc' of type 'str' could not be converted to Float"),
    (["seed=abc"], "error: seed=abc: Value 'abc' of type 'str' could not be converted to Integer"),
    (["training.lrr=1"], "has no setting 'training.lrr' (did you mean training.lr?)"),
    (["data.batch_sise=3"], "has no setting 'data.batch_sise' (did you mean data.batch_size?)"),
    (["scale=huge"], "no config 'scale/huge'; available: desk, paper, smoke, test"),
    (["training.lr=[1"], "training.lr=[1: not a valid override"),
])
def test_train_override_errors_are_one_line(monkeypatch, capsys, args, want):
    line = _in_process(monkeypatch, capsys, "train", ["+ablation=wrench", *args])
    assert want in line
    assert "To append" not in line and "full_key" not in line


@pytest.mark.parametrize("args, want", [
    (["scale=huge"], "python eval.py has no setting or config group 'scale'; its settings and groups: "
                     "python eval.py --help"),
    (["n_scene=3"], "has no setting 'n_scene' (did you mean n_scenes?)"),
    (["guard.start_fractoin=0.4"],
     "has no setting 'guard.start_fractoin' (did you mean guard.start_fraction?)"),
])
def test_eval_override_errors_are_one_line(monkeypatch, capsys, args, want):
    assert want in _in_process(monkeypatch, capsys, "eval", args)


def test_output_folder_naming_a_file_is_refused_before_hydra_creates_it(monkeypatch, capsys, tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("x")
    line = _in_process(monkeypatch, capsys, "train", ["+ablation=wrench", f"run_dir={f}"])
    assert line == f"error: run_dir={f} is a file; give a folder (new or existing) for the output"
    line = _in_process(monkeypatch, capsys, "train", ["+ablation=wrench", f"run_dir={f}/run"])
    assert f"is inside {f}, which is a file" in line
    assert f"out={f} is a file" in _in_process(monkeypatch, capsys, "eval", [f"out={f}", "checkpoint=x"])
    assert f.read_text() == "x"


BUGGY_COMMAND = """
import sys
import hydra
from forcediff.cli import CONF_DIR, exit_on_user_error
from forcediff.cli.hydra_errors import run_hydra_main

@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="eval")
@exit_on_user_error
def buggy(cfg):
    from omegaconf import OmegaConf
    return OmegaConf.create({"a": 1}).b.c      # an OmegaConf error of the command's own code

run_hydra_main(buggy, "eval", "python eval.py")
"""


def test_a_bug_inside_the_command_keeps_its_traceback(tmp_path):
    """Only Hydra's composition errors become one line: an exception of the command itself is
    a bug and keeps its traceback (a subprocess: the job configures logging process-wide)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("HYDRA_FULL_ERROR", None)
    r = subprocess.run([sys.executable, "-c", BUGGY_COMMAND, f"out={tmp_path / 'out'}",
                        "hydra.output_subdir=null"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1
    assert "Traceback" in r.stderr and "ConfigAttributeError" in r.stderr and "error: " not in r.stderr


def test_train_py_reproduction_exits_2_with_one_line(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("HYDRA_FULL_ERROR", None)
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "+ablation=wrench", "training.lr=abc"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == USER_ERROR_EXIT
    assert r.stderr.strip() == ("error: training.lr=abc: Value 'abc' of type 'str' could not be converted "
                                "to Float")
    assert not (tmp_path / "outputs").exists()            # nothing was created
