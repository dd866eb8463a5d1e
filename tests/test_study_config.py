"""The studies' Hydra settings (conf/study/*.yaml, forcediff/study/config.py): they compose at
every scale with the scale's values, every study command of the README, the docs and the
committed results' logs still composes, a bad key is one line naming it, and the thin script
and ``forcediff-study`` run the same plan."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import run_at_once

from forcediff.study import beyond
from forcediff.study.ablation import help_text, plan_text
from forcediff.study.config import ABLATION_CONFIG, BEYOND_CONFIG, compose_study, split_arguments
from forcediff.study.plan import parse_args

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"ablation_study.py": parse_args, "beyond_study.py": beyond.parse_args}


def test_ablation_config_takes_the_scales_values_unless_given():
    desk = parse_args(["scale=desk"])[0]
    assert (desk["n_scenes"], desk["max_steps"], desk["n_videos"]) == (40, None, 2)
    assert desk["influence_windows"] == 64
    assert desk["curve"] and desk["ship"] and desk["envs_per_worker"] == 8
    test = parse_args(["scale=test"])[0]
    assert (test["n_scenes"], test["max_steps"], test["envs_per_worker"]) == (1, 10, 1)
    assert not test["curve"] and not test["ship"]
    given = parse_args(["scale=test", "max_steps=null", "n_scenes=3", "ship=true"])[0]
    assert (given["max_steps"], given["n_scenes"], given["ship"]) == (None, 3, True)   # the command line wins
    paper = parse_args(["scale=paper"])[0]
    assert (paper["n_scenes"], paper["influence_windows"], paper["n_videos"]) == (40, 256, 3)
    assert parse_args([])[0]["scale"] == "smoke" and parse_args([])[0]["n_scenes"] == 2


def test_beyond_config_composes_with_the_same_scales():
    for scale, n, envs in (("desk", 40, 8), ("smoke", 2, 1), ("test", 1, 1)):
        cfg = compose_study(BEYOND_CONFIG, [f"scale={scale}"])
        assert (cfg.n_scenes, cfg.envs_per_worker) == (n, envs)
    assert compose_study(BEYOND_CONFIG, ["scale=test"]).max_steps == 10


def test_a_comma_separated_value_is_one_string_not_a_sweep():
    mine, train_o, eval_o = split_arguments(
        ["only=collect,train:wrench_tactile", "train.policy.down_dims=[16,32]", "eval.seed=2"], "p")
    assert mine == ["only='collect,train:wrench_tactile'"]
    assert train_o == ["policy.down_dims=[16,32]"] and eval_o == ["seed=2"]
    assert compose_study(ABLATION_CONFIG, mine).only == "collect,train:wrench_tactile"


@pytest.mark.parametrize("argv, needles", [
    (["n_scene=3"], ["unknown key 'n_scene'", "conf/study/ablation.yaml", "n_scenes"]),
    (["envs_per_worker=many"], ["envs_per_worker='many' is not an integer"]),
    (["expert=maybe"], ["expert='maybe' is not a boolean"]),
    (["scale=huge"], ["scale='huge'", "desk"]),
    (["scales.desk.n_scene=2"], ["unknown key 'scales.desk.n_scene'"]),
    (["only=trian"], ["unknown stage 'trian'"]),
    (["stop_after=eval"], ["stop_after='eval'"]),
    (["n_scenes"], ["'n_scenes' is not key=value"]),
    (["train.training.stop_after_epoch=two"], ["train.training.stop_after_epoch='two' is not an integer"]),
])
def test_a_bad_argument_is_one_line_naming_it(argv, needles):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    msg = str(e.value)
    assert "\n" not in msg and all(n in msg for n in needles), msg


def test_beyond_refuses_the_study_s_own_keys_by_name():
    with pytest.raises(SystemExit, match=r"unknown key 'influence_windows' \(conf/study/beyond.yaml\)"):
        beyond.parse_args(["influence_windows=3"])


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(where, script, arguments) of every study command in README.md and docs/*.md
    (``python experiments/<script> ...`` or ``forcediff-study ...``, up to a ``#`` comment or
    the closing backtick), and of every call recorded in the committed results' logs."""
    pattern = re.compile(r"(?:python experiments/(ablation_study\.py|beyond_study\.py)|(forcediff-study))"
                         r"((?: [^`#\n]*)?)")
    found = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for i, line in enumerate(doc.read_text().splitlines(), 1):
            for m in pattern.finditer(line):
                script = m.group(1) or "ablation_study.py"
                found.append((f"{doc.name}:{i}", script, shlex.split(m.group(3).rstrip(" \\"))))
    for log in sorted((ROOT / "results").glob("*/commands.txt")):
        for i, line in enumerate(log.read_text().splitlines(), 1):
            m = re.match(r"# (?:study|beyond): \S+ \S+/experiments/(\w+\.py)(.*)$", line)
            if m:
                found.append((f"{log.relative_to(ROOT)}:{i}", m.group(1), shlex.split(m.group(2))))
    return found


def test_every_documented_and_recorded_study_command_composes():
    found = documented_commands()
    assert len(found) >= 20 and {s for _, s, _ in found} == set(SCRIPTS)
    assert any(w.startswith("results/desk_first/commands.txt") for w, _, _ in found)
    seen = set()
    for where, script, argv in found:
        if {"--help", "-h"} & set(argv) or (script, *argv) in seen:
            continue
        seen.add((script, *argv))
        try:
            SCRIPTS[script](argv)
        except SystemExit as e:
            pytest.fail(f"{where}: {script} {shlex.join(argv)}: {e}")


def test_help_names_the_command_and_lists_every_setting():
    text = help_text("forcediff-study")
    assert "    forcediff-study scale=desk " in text
    assert "    python experiments/ablation_study.py" not in text
    assert "conf/study/ablation.yaml:" in text and "curve_first_scene: 40" in text
    assert "python experiments/ablation_study.py scale=desk" in help_text("/x/experiments/ablation_study.py")


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


def test_thin_script_and_forcediff_study_run_the_same_plan():
    """Both commands construct the same plan (``--cfg job`` prints it and runs nothing), the
    one this process builds; a bad key ends either in one line, exit status not 0."""
    argv = ["scale=desk", "only=train:wrench_tactile,evaluate", "n_scenes=3", "train.seed=1",
            "train.training.stop_after_epoch=2", "eval.latency_steps=1"]
    script, installed, bad = run_at_once(_run, [
        [str(ROOT / "experiments" / "ablation_study.py"), *argv, "--cfg", "job"],
        ["-c", "from forcediff.study.cli import main; main()", *argv, "--cfg", "job"],
        [str(ROOT / "experiments" / "ablation_study.py"), "n_scene=3"]])
    assert script.returncode == 0 and installed.returncode == 0, script.stderr + installed.stderr
    assert script.stdout == installed.stdout == plan_text(*parse_args(argv))
    assert "stop_after_epoch: 2" in script.stdout and "- seed=1" in script.stdout
    lines = [s for s in bad.stderr.splitlines() if s.strip()]
    assert bad.returncode != 0 and len(lines) == 1 and "unknown key 'n_scene'" in lines[0], bad.stderr
