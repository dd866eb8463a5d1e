"""resume=true continues only what it checked: the composed config against the checkpoint's
(refused by name outside the few settings that may change, which are recorded), the dataset by
content id (a copy elsewhere is fine, another buffer is not), and nothing in the run folder is
rewritten by a refused resume. A SIGKILL at every file write of the last epoch's save leaves
best, latest and summary.json agreeing once the run is resumed."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import torch
from conftest import compose_train_config

from forcediff.collect import collect_demos
from forcediff.model.export import read_export
from forcediff.testing.processes import fork_and_kill, killed_at_replace
from forcediff.workspace.checkpoint import load_checkpoint
from forcediff.workspace.config import ConfigError
from forcediff.workspace.resume import best_epoch, check_resumed_config, config_changes, may_change
from forcediff.workspace.train import train

ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 1, "success_step": 24, "max_steps": 30}
AGENT = {"_target_": "_trace_env.CountingAgent"}


def _collect(path: Path, n: int, **env) -> Path:
    collect_demos(path, n, env={**ENV, **env}, agent=AGENT, workers=1, progress=False, keep="all")
    return path


@pytest.fixture(scope="module")
def buffers(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume_data")
    a = _collect(root / "a.zarr", 4)
    shutil.copytree(a, root / "a_copy.zarr")
    return {"a": a, "copy": root / "a_copy.zarr", "other": _collect(root / "other.zarr", 4,
                                                                    net_trace=[2.0] * 30)}


def _common(buffer: Path, run_dir: Path) -> list[str]:
    return ["+ablation=wrench", "scale=test", f"task.dataset_path={buffer}", "task.n_demos=0",
            f"run_dir={run_dir}", "data.val_fraction=0.25", "training.num_epochs=2", "training.lr=3e-3"]


@pytest.fixture(scope="module")
def half_run(buffers, tmp_path_factory):
    """A run stopped after epoch 1 of 2 (what every resume below continues)."""
    run = tmp_path_factory.mktemp("half") / "run"
    train(compose_train_config(_common(buffers["a"], run) + ["training.stop_after_epoch=1"]))
    return run


def _copy(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst, symlinks=True)
    return dst


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- config
SLOW = pytest.mark.slow


@pytest.mark.parametrize("override, key", [
    ("training.lr=5e-3", "training.lr: 0.003 in the checkpoint, 0.005 now"),
    pytest.param("seed=1", "seed: 0 in the checkpoint, 1 now", marks=SLOW),
    ("data.batch_size=2", "data.batch_size: 4 in the checkpoint, 2 now"),
    pytest.param("policy.num_inference_steps=3", "policy.num_inference_steps", marks=SLOW),
    pytest.param("task.n_demos=2", "task.n_demos: 0 in the checkpoint, 2 now", marks=SLOW),
])
def test_resume_with_another_setting_is_refused_by_name_and_writes_nothing(buffers, half_run, tmp_path,
                                                                          override, key):
    run = _copy(half_run, tmp_path / "run")
    before = _files(run)
    t = time.perf_counter()
    with pytest.raises(ConfigError, match=key.replace("(", r"\(").replace(")", r"\)")) as err:
        train(compose_train_config(_common(buffers["a"], run) + ["resume=true", override]))
    assert time.perf_counter() - t < 10       # refused before the policy or the data are built
    assert "\n" not in str(err.value) and "start a new run_dir" in str(err.value)
    assert _files(run) == before               # config.yaml, checkpoints, summary: untouched


def test_resume_on_another_buffer_of_the_same_shape_is_refused_a_copy_is_not(buffers, half_run, tmp_path):
    run = _copy(half_run, tmp_path / "run")
    before = _files(run)
    with pytest.raises(ConfigError,
                       match=r"other\.zarr holds other demonstrations than the run was trained on"):
        train(compose_train_config(_common(buffers["other"], run) + ["resume=true"]))
    assert _files(run) == before
    # the same demonstrations under another path: resumed, recorded, and config.yaml names the copy
    train(compose_train_config(_common(buffers["copy"], run) + ["resume=true", "training.num_epochs=3"]))
    s = json.loads((run / "summary.json").read_text())
    assert [h["epoch"] for h in s["history"]] == [1, 2, 3]
    assert s["resumes"] == [{"epoch": 1, "changed": {
        "task.dataset_path": [str(buffers["a"]), str(buffers["copy"])], "training.num_epochs": [2, 3],
        "training.stop_after_epoch": [1, None]}}]
    latest = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert latest["progress"]["resumes"] == s["resumes"]
    assert latest["dataset"]["content_id"] == s["dataset_content_id"]
    cfg = (run / "config.yaml").read_text()
    assert f"dataset_path: {buffers['copy']}" in cfg and "num_epochs: 3" in cfg


@pytest.mark.slow
def test_resume_on_a_grown_buffer_is_refused(buffers, half_run, tmp_path):
    run = _copy(half_run, tmp_path / "run")
    grown = _collect(shutil.copytree(buffers["a"], tmp_path / "grown.zarr"), 5)
    with pytest.raises(ConfigError, match="holds other demonstrations"):
        train(compose_train_config(_common(grown, run) + ["resume=true"]))


def test_config_comparison_flattens_and_names_keys():
    assert config_changes({"a": {"b": 1, "c": [1, 2]}, "d": True}, {"a": {"b": 1.0, "c": [1, 3]},
                                                                    "d": 1}) == \
        {"a.c": ([1, 2], [1, 3]), "d": (True, 1)}
    assert config_changes({"x": float("nan")}, {"x": float("nan"), "y": 2}) == {"y": ("(absent)", 2)}
    assert may_change("logging.mode") and may_change("training.num_epochs")
    assert not may_change("training.lr") and not may_change("training.num_epochs_x")


def test_a_setting_newer_than_the_checkpoint_resumes_only_while_it_is_off():
    stored = {"training": {"lr": 1e-4}}
    for off in (None, False, [], {}):
        now = {"training": {"lr": 1e-4, "init_from": off}}
        assert check_resumed_config(stored, now, "latest.pt") == {"training.init_from": ["(absent)", off]}
    with pytest.raises(ConfigError, match=r"training.init_from: '\(absent\)' in the checkpoint, 'x.pt' now"):
        check_resumed_config(stored, {"training": {"lr": 1e-4, "init_from": "x.pt"}}, "latest.pt")
    with pytest.raises(ConfigError, match="training.lr"):   # a stored key that vanished is no new setting
        check_resumed_config({"training": {"lr": 1e-4, "old": None}}, {"training": {"lr": 2e-4}}, "latest.pt")


# ----------------------------------------------------------------------------- SIGKILL during the saves
def _assert_files_agree(run: Path) -> None:
    ck = run / "checkpoints"
    latest = load_checkpoint(ck / "latest.pt")
    best = load_checkpoint(ck / "best.pt")
    want = best_epoch(latest["progress"])
    assert want is not None and best["progress"]["epoch"] == want
    ex = read_export(ck / "best")
    assert ex.config["source"]["epoch"] == want
    for k, v in best["ema_model"].items():       # the export holds best.pt's EMA weights
        assert torch.equal(ex.state[k], v), k
    s = json.loads((run / "summary.json").read_text())
    assert s["best_val_loss"] == latest["progress"]["best_val_loss"] == best["progress"]["best_val_loss"]
    assert s["global_step"] == latest["progress"]["global_step"]
    assert s["final_train_loss"] == latest["progress"]["history"][-1]["train_loss"]
    assert s["history"] == latest["progress"]["history"]


# latest.pt, best.pt (link), best/model.safetensors, best/config.json, summary.json; 6 = not killed
KILL_POINTS = [2, pytest.param(4, marks=SLOW)]
ALL_KILL_POINTS = [1, 2, 3, 4, 5, 6]


def _kill_during_the_last_save(buffers, half_run, tmp_path, kill_at):
    run = _copy(half_run, tmp_path / "run")
    cfg = compose_train_config(_common(buffers["a"], run) + ["resume=true"])
    got = fork_and_kill(killed_at_replace, lambda: train(cfg), run, kill_at)
    assert got == (b"d" if kill_at == 6 else b"k")
    train(compose_train_config(_common(buffers["a"], run) + ["resume=true"]))
    _assert_files_agree(run)
    latest = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert latest["progress"]["epoch"] == 2 and best_epoch(latest["progress"]) == 2   # epoch 2 improved


def test_the_last_epoch_improves_so_every_save_writes_all_files(buffers, half_run):
    latest = load_checkpoint(half_run / "checkpoints" / "latest.pt")
    assert best_epoch(latest["progress"]) == 1 and latest["progress"]["epoch"] == 1


@pytest.mark.parametrize("kill_at", KILL_POINTS)
def test_kill_during_the_last_save_then_resume_leaves_best_latest_and_summary_agreeing(
        buffers, half_run, tmp_path, kill_at):
    """2: after latest.pt is replaced, before best.pt (the issue's reproduction); 4: between
    the export's two files (best/ torn: its config.json is the older epoch's)."""
    _kill_during_the_last_save(buffers, half_run, tmp_path, kill_at)


@pytest.mark.slow
@pytest.mark.parametrize("kill_at", ALL_KILL_POINTS)
def test_kill_at_every_file_write_of_the_last_save(buffers, half_run, tmp_path, kill_at):
    _kill_during_the_last_save(buffers, half_run, tmp_path, kill_at)
