"""The command-line layer (forcediff.cli): user errors end in one line without a traceback,
real bugs keep theirs, eval's env=sim, the --help texts, the run announcement after training
(outputs/train/latest, the evaluation command), the study's installed defaults and the
packaged config directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import run_at_once

from forcediff.cli import CONF_DIR, USER_ERROR_EXIT, exit_on_user_error, one_line
from forcediff.cli.train import evaluation_command, run_dir_overrides, shown, update_latest
from forcediff.study.cli import study_argv

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled")
    env.pop("HYDRA_FULL_ERROR", None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def _run_all(commands: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess]:
    """The commands run at once, each as :func:`_run` would (one thread each), in order."""
    return run_at_once(lambda args: _run(args, cwd), commands)


def _one_line_error(r: subprocess.CompletedProcess, *needles: str) -> str:
    assert r.returncode == USER_ERROR_EXIT, r.stdout[-2000:] + r.stderr[-2000:]
    lines = [s for s in r.stderr.splitlines() if s.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ----------------------------------------------------------------------------- user errors (subprocesses)
def test_eval_user_errors_are_one_line(tmp_path):
    eval_py = str(ROOT / "eval.py")
    missing = tmp_path / "nope.pt"
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    none, absent, garbled = _run_all([[eval_py, f"out={tmp_path / 'o'}"],
                                      [eval_py, f"checkpoint={missing}", f"out={tmp_path / 'o'}"],
                                      [eval_py, f"checkpoint={text}", "env=sim", f"out={tmp_path / 'o'}"]],
                                     tmp_path)
    _one_line_error(none, "no checkpoint")
    _one_line_error(absent, f"checkpoint={missing}", "no such file")
    line = _one_line_error(garbled, str(text))
    assert "weights_only" not in line


@pytest.mark.slow
def test_train_user_errors_are_one_line(tmp_path):
    train_py = str(ROOT / "train.py")
    missing = tmp_path / "recorded.zarr"
    _one_line_error(_run([train_py, "+ablation=wrench", "scale=test", "task=real_cabinet",
                          f"task.dataset_path={missing}", f"run_dir={tmp_path / 'run'}"], tmp_path),
                    str(missing), "task.dataset_path")
    _one_line_error(_run([train_py, "+ablation=wrench", "scale=test", "task.n_demos=-1",
                          f"run_dir={tmp_path / 'run2'}"], tmp_path), "task.n_demos")


@pytest.mark.slow
def test_study_and_convert_user_errors_are_one_line(tmp_path):
    r = _run(["-c", "from forcediff.study.cli import main; main()", "only=bogus"], tmp_path)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len([s for s in r.stderr.splitlines() if s.strip()]) == 1, r.stderr
    _one_line_error(_run(["-m", "forcediff.data.convert", "to-lerobot", str(tmp_path / "none.zarr"),
                          str(tmp_path / "out")], tmp_path), "none.zarr")


# ----------------------------------------------------------------------------- the helper itself
def test_exit_on_user_error_keeps_bugs_and_joins_lines(capsys):
    from forcediff.workspace.config import ConfigError

    @exit_on_user_error
    def bad_value():
        raise ConfigError("config key `x`: wrong\n  choose one of a, b")

    with pytest.raises(SystemExit) as e:
        bad_value()
    assert e.value.code == USER_ERROR_EXIT
    assert capsys.readouterr().err == "error: config key `x`: wrong; choose one of a, b\n"

    @exit_on_user_error
    def bug():
        raise KeyError("a bug")

    with pytest.raises(KeyError):
        bug()
    assert one_line(RuntimeError("")) == "RuntimeError"


# ----------------------------------------------------------------------------- eval env=sim, --help
def test_eval_env_is_a_config_group(tmp_path):
    r, default = _run_all([[str(ROOT / "eval.py"), "env=sim", "env.sensor_noise=false", "--cfg", "job"],
                           [str(ROOT / "eval.py"), "--cfg", "job"]], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "_target_: forcediff.sim.env.CabinetEnv" in r.stdout and "sensor_noise: false" in r.stdout
    assert "\nenv: null" in default.stdout


def test_help_says_what_each_command_does_and_its_groups(tmp_path):
    train, ev, col = (r.stdout for r in _run_all(
        [[str(ROOT / "train.py"), "--help"], [str(ROOT / "eval.py"), "--help"],
         [str(ROOT / "experiments" / "collect_sim_demos.py"), "--help"]], tmp_path))
    assert train.startswith("Train a force-informed diffusion policy")
    assert "+ablation" in train and "scale" in train and "agent" not in train
    assert "| dropout (" in train           # the fifth choice of +ablation
    assert ev.startswith("Evaluate trained policies") and "No other config groups apply" in ev
    assert "n_scenes: 40" in ev
    assert col.startswith("Collect simulated demonstrations") and "n_demos: 100" in col
    for out in (train, ev, col):
        assert "Powered by Hydra" not in out


# ----------------------------------------------------------------------------- after training
def test_update_latest_replaces_the_link(tmp_path):
    a = tmp_path / "outputs" / "train" / "2026-01-01" / "a"
    b = tmp_path / "outputs" / "train" / "2026-01-02" / "b"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    link = update_latest(a, tmp_path)
    assert link == tmp_path / "outputs" / "train" / "latest" and link.resolve() == a.resolve()
    assert os.readlink(link) == os.path.join("2026-01-01", "a")   # relative: the tree can move
    update_latest(b, tmp_path)
    assert link.resolve() == b.resolve()
    assert sorted(p.name for p in link.parent.iterdir()) == ["2026-01-01", "2026-01-02", "latest"]
    assert shown(link, tmp_path) == os.path.join("outputs", "train", "latest")


def test_evaluation_command_prefers_the_best_export(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    assert evaluation_command(run, tmp_path).endswith(
        "checkpoint=run/checkpoints/latest.pt out=run/eval")
    (run / "checkpoints" / "best").mkdir()
    assert evaluation_command(run, tmp_path).endswith("checkpoint=run/checkpoints/best out=run/eval")
    assert evaluation_command(run, tmp_path / "elsewhere").split()[-1] == f"out={run / 'eval'}"


def test_run_dir_overrides(monkeypatch):
    monkeypatch.delenv("RANK", raising=False)
    assert run_dir_overrides(["+ablation=wrench", "run_dir=runs/a"]) == ["hydra.run.dir=runs/a"]
    assert run_dir_overrides(["-m", "run_dir=runs/a"]) == []
    assert run_dir_overrides(["run_dir=null"]) == []
    # a resume keeps the first call's .hydra/ (a refused resume must not rewrite it)
    assert run_dir_overrides(["run_dir=runs/a", "resume=true"]) == ["hydra.run.dir=runs/a",
                                                                     "hydra.output_subdir=null"]


# ----------------------------------------------------------------------------- packaging
def test_study_results_default_when_installed():
    assert study_argv(["scale=desk"], installed=True) == ["scale=desk", "results=results/desk"]
    assert study_argv(["scale=desk", "results=r"], installed=True) == ["scale=desk", "results=r"]
    assert study_argv(["scale=smoke"], installed=True) == ["scale=smoke"]
    assert study_argv(["scale=desk"], installed=False) == ["scale=desk"]


def test_packaged_conf_is_the_checkouts():
    """forcediff/conf (what a wheel carries) is the top-level conf/ of the checkout."""
    assert CONF_DIR.resolve() == (ROOT / "conf").resolve()
    root = Path(__file__).resolve().parents[1] / "forcediff" / "study" / "run_root"
    for name in ("train.py", "eval.py"):
        assert (root / name).resolve() == (ROOT / name).resolve(), name
