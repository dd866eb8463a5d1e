"""Arguments a user types are checked at once, naming the key (issue: ``n_scenes=abc`` gave a
TypeError from deep inside, ``max_steps=0`` ran, ``max_attempts=0`` blamed the agent)."""

from pathlib import Path

import pytest
from _trace_env import CountingAgent, ForceTraceEnv
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from forcediff.arguments import checked_int
from forcediff.collect import CollectionError, collect_demos, default_dataset_path
from forcediff.rollout import run_episode
from forcediff.workspace.config import ConfigError
from forcediff.workspace.evaluate import EvaluationError, evaluate

CONF = Path(__file__).resolve().parents[1] / "conf"


def _compose(name: str, overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


@pytest.mark.parametrize("override, match", [
    ("n_scenes=abc", "n_scenes must be an integer, got 'abc'"),
    ("n_scenes=2.5", "n_scenes must be an integer, got 2.5"),
    ("n_scenes=0", "n_scenes must be >= 1, got 0"),
    ("max_steps=0", "max_steps must be >= 1, got 0"),
    ("first_scene=-1", "first_scene must be >= 0"),
    ("latency_steps=x", "latency_steps must be an integer"),
])
def test_eval_settings_typed_on_the_command_line_are_named(tmp_path, override, match):
    cfg = _compose("eval", [override, f"out={tmp_path}"])
    with pytest.raises(EvaluationError, match=match):
        evaluate([], cfg.n_scenes, cfg.out, env=ForceTraceEnv, workers=1, max_steps=cfg.max_steps,
                 n_videos=cfg.n_videos, latency_steps=cfg.latency_steps, first_scene=cfg.first_scene,
                 progress=False)
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_collection_arguments_are_named_before_any_buffer_exists(tmp_path):
    cfg = _compose("collect", ["n_demos=abc"])
    with pytest.raises(CollectionError, match="n_demos must be an integer, got 'abc'"):
        default_dataset_path(cfg.task, cfg.n_demos)
    with pytest.raises(CollectionError, match="n_demos must be an integer"):
        collect_demos(tmp_path / "a.zarr", cfg.n_demos, workers=1, progress=False)
    with pytest.raises(CollectionError, match="max_attempts must be >= 1, got 0"):
        collect_demos(tmp_path / "b.zarr", 3, workers=1, max_attempts=0, progress=False)
    assert not list(tmp_path.iterdir())


def test_max_steps_zero_is_refused_by_the_rollout_loop():
    with pytest.raises(ValueError, match="max_steps must be >= 1, got 0"):
        run_episode(ForceTraceEnv(), CountingAgent(), seed=0, max_steps=0)
    assert run_episode(ForceTraceEnv(), CountingAgent(), seed=0, max_steps=2.0).n_steps == 2


def test_zero_demos_on_a_sim_task_without_a_buffer_fails_at_once(tmp_path):
    from forcediff.workspace.train import train

    missing = tmp_path / "none.zarr"
    cfg = _compose("config", ["+ablation=wrench", "scale=test", "task.n_demos=0",
                              f"task.dataset_path={missing}", f"run_dir={tmp_path / 'run'}"])
    with pytest.raises(ConfigError, match="task.n_demos.*holds none"):
        train(cfg)
    assert not missing.exists() and not (tmp_path / "run").exists()


def test_checked_int_refuses_bools_and_accepts_integral_floats():
    assert checked_int("k", 3.0) == 3 and checked_int("k", None, optional=True) is None
    with pytest.raises(ValueError, match="k must be an integer, got True"):
        checked_int("k", True)
    with pytest.raises(ValueError, match="k must be an integer, got None"):
        checked_int("k", None)
