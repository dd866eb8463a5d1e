"""Mistyped or impossible arguments on the command line (Hydra overrides) of ``eval.py``,
``experiments/collect_sim_demos.py`` and ``train.py``.

*Refused cleanly*: the run stops before any work with the library's own error naming the
key (``n_scenes must be an integer, got 'abc'``), instead of a ``TypeError`` from deep inside,
a run that does nothing (``max_steps=0``), a misleading cause (``max_attempts=0`` blamed the
agent), or a late failure (``task.n_demos=0`` on a sim task with no buffer). On the real task
``task.n_demos=0`` means "every episode" and stays valid. *Data lost*: the run went ahead.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

CLASS_NAME = "CLI arguments"
CONF = Path(__file__).resolve().parents[2] / "conf"


def _compose(name, overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _named(fn, error, key):
    """``fn()`` must raise ``error`` whose message names ``key``."""
    def run() -> str:
        try:
            fn()
        except error as e:
            if key not in str(e):
                raise AssertionError(f"error does not name {key}: {e}") from e
            return "fine"
        return "lost"
    return run


def _eval(override, key):
    from forcediff.workspace.evaluate import EvaluationError, evaluate

    def go():
        with tempfile.TemporaryDirectory() as tmp:
            cfg = _compose("eval", [override, f"out={tmp}"])
            evaluate([], cfg.n_scenes, cfg.out, workers=1, max_steps=cfg.max_steps, n_videos=cfg.n_videos,
                     latency_steps=cfg.latency_steps, first_scene=cfg.first_scene, progress=False)
    return _named(go, EvaluationError, key)


def _collect(overrides, key):
    from forcediff.collect import CollectionError, collect_demos, default_dataset_path

    def go():
        with tempfile.TemporaryDirectory() as tmp:
            cfg = _compose("collect", overrides)
            out = Path(tmp) / "demos.zarr" if cfg.out is None else Path(tmp) / "x.zarr"
            default_dataset_path(cfg.task, cfg.n_demos)
            collect_demos(out, cfg.n_demos, workers=1, max_attempts=cfg.max_attempts, progress=False)
    return _named(go, CollectionError, key)


def _train(overrides, error_name, key):
    def go():
        from forcediff.workspace.train import train

        with tempfile.TemporaryDirectory() as tmp:
            cfg = _compose("config", ["+ablation=wrench", "scale=test", f"run_dir={tmp}/run",
                                      f"task.dataset_path={tmp}/none.zarr"] + overrides)
            train(cfg)

    def run() -> str:
        try:
            go()
        except Exception as e:  # noqa: BLE001 - the type is checked by name below
            names = {t.__name__ for t in type(e).__mro__}
            if error_name in names and key in str(e):
                return "fine"
            raise
        return "lost"
    return run


def _real_zero_demos_stays_valid() -> str:
    from forcediff.workspace.config import validate_config

    c = validate_config(_compose("config", ["+ablation=wrench", "scale=test", "task=real_cabinet",
                                            "task.n_demos=0"]))
    return "fine" if c.task.n_demos == 0 else "lost"


def cases():
    return [
        ("eval n_scenes=abc", _eval("n_scenes=abc", "n_scenes")),
        ("eval n_scenes=0", _eval("n_scenes=0", "n_scenes")),
        ("eval n_scenes=2.5", _eval("n_scenes=2.5", "n_scenes")),
        ("eval max_steps=0", _eval("max_steps=0", "max_steps")),
        ("eval max_steps=abc", _eval("max_steps=abc", "max_steps")),
        ("eval first_scene=-3", _eval("first_scene=-3", "first_scene")),
        ("eval latency_steps=-1", _eval("latency_steps=-1", "latency_steps")),
        ("eval n_videos=many", _eval("n_videos=many", "n_videos")),
        ("collect n_demos=abc", _collect(["n_demos=abc"], "n_demos")),
        ("collect n_demos=-1", _collect(["n_demos=-1"], "n_demos")),
        ("collect max_attempts=0", _collect(["n_demos=3", "max_attempts=0"], "max_attempts")),
        ("train task.n_demos=abc", _train(["task.n_demos=abc"], "ConfigCompositionException", "n_demos")),
        ("train task.n_demos=0 on sim, no buffer", _train(["task.n_demos=0"], "ConfigError", "task.n_demos")),
        ("train task.collect_max_attempts=0", _train(["task.collect_max_attempts=0"], "ConfigError",
                                                      "task.collect_max_attempts")),
        ("train task.n_demos=0 on real stays valid", _real_zero_demos_stays_valid),
    ]
