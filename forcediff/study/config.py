"""The studies' settings: typed schemas in Hydra's ConfigStore, composed from
``conf/study/ablation.yaml`` and ``conf/study/beyond.yaml`` (with the per-scale evaluation
defaults of ``conf/study/scales.yaml``), with every composition error as one line.

A study's command line is ``KEY=VALUE`` overrides of its config, plus two prefixes that are not
its own: ``train.<key>=v`` goes to ``train.py`` (the training config), ``eval.<key>=v`` to the
evaluation. A value with a comma (``only=collect,train:wrench_tactile``) is one string, never
a Hydra sweep. A key set to ``???`` in the YAML is the scale's (``scales.<scale>.<key>``)
unless the command line gives it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

STUDY_CONF = "study"
"""The studies' config folder below the conf folder: composed as its own search path, so that
``scale=`` is the study's key, not the training config's ``scale`` group."""
ABLATION_CONFIG, BEYOND_CONFIG = "ablation", "beyond"
"""The studies' config names (``conf/study/<name>.yaml``)."""
PASSTHROUGH = ("train.", "eval.")
"""Prefixes of the overrides a study hands on (to train.py, to the evaluation)."""


@dataclass
class ScaleSettings:
    """The evaluation side of one training scale (``conf/scale/<name>.yaml`` sets the demos and
    the training budget): scenes per policy, the step limit (None = the task's 120 s), videos,
    observation windows of the influence analysis, whether the learning curve runs and the
    trained policy is shipped, episodes per evaluation worker."""

    n_scenes: int = MISSING
    max_steps: Optional[int] = None
    n_videos: int = MISSING
    influence_windows: int = MISSING
    curve: bool = MISSING
    ship: bool = MISSING
    envs_per_worker: int = MISSING
    oracle: bool = False
    earlier_results: Optional[str] = None
    scaling: List[int] = field(default_factory=list)


@dataclass
class StudySettings:
    """The settings both studies share: scale, folders, workers, which stages, which scenes."""

    scale: str = "smoke"
    out: Optional[str] = None
    results: Optional[str] = None
    workers: str = "auto"
    device: str = "auto"
    dataset: Optional[str] = None
    only: Optional[str] = None
    stop_after: Optional[str] = None
    first_scene: int = 0
    n_scenes: int = MISSING
    max_steps: Optional[int] = MISSING
    n_videos: int = MISSING
    envs_per_worker: int = MISSING
    scales: Dict[str, ScaleSettings] = field(default_factory=dict)


@dataclass
class AblationStudyConfig(StudySettings):
    """``conf/study/ablation.yaml`` (every key is described there)."""

    expert: bool = True
    oracle: bool = MISSING
    oracle_agent: Dict[str, Any] = field(default_factory=dict)
    earlier_results: Optional[str] = MISSING
    demos: Optional[int] = None
    scaling: List[int] = MISSING
    curve_first_scene: int = 40
    curve_n_scenes: int = 10
    curve_points: int = 4
    influence_windows: int = MISSING
    curve: bool = MISSING
    ship: bool = MISSING


@dataclass
class BeyondStudyConfig(StudySettings):
    """``conf/study/beyond.yaml`` (every key is described there)."""

    study_out: Optional[str] = None
    study_results: Optional[str] = None


def register_study_configs() -> None:
    """Register the two schemas (``study_ablation_schema``, ``study_beyond_schema``, the first
    entries of the YAML files' defaults lists) in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="study_ablation_schema", node=AblationStudyConfig)
    cs.store(name="study_beyond_schema", node=BeyondStudyConfig)


def split_arguments(argv: list[str], program: str) -> tuple[list[str], list[str], list[str]]:
    """``KEY=VALUE`` arguments -> (the study's own overrides, ``train.<key>=v`` as train.py
    overrides, ``eval.<key>=v`` as evaluation overrides). Raises SystemExit naming an argument
    that is not ``KEY=VALUE``."""
    mine, train_o, eval_o = [], [], []
    for a in argv:
        k, eq, v = a.partition("=")
        if not eq:
            raise SystemExit(f"argument {a!r} is not key=value (see {program} --help)")
        if k.startswith("train."):
            train_o.append(f"{k[6:]}={v}")
        elif k.startswith("eval."):
            eval_o.append(f"{k[5:]}={v}")
        else:
            mine.append(_one_value(k, v))
    return mine, train_o, eval_o


def _one_value(key: str, value: str) -> str:
    """``key=value`` with a comma-separated value quoted, so that Hydra reads one string."""
    if "," not in value or value[:1] in ("'", '"', "[", "{"):
        return f"{key}={value}"
    return f"{key}='" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def compose_study(config_name: str, overrides: list[str], conf_dir: Path | None = None) -> DictConfig:
    """``conf/study/<config_name>.yaml`` composed with ``overrides``; the scale's values filled
    in for the keys left at ``???``. Raises SystemExit with one line naming the key (an unknown key, a
    value of the wrong type, an unknown scale)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if conf_dir is None:
        from forcediff.cli import CONF_DIR as conf_dir
    register_study_configs()
    GlobalHydra.instance().clear()
    try:
        study_dir = str((Path(conf_dir) / STUDY_CONF).resolve())
        with initialize_config_dir(config_dir=study_dir, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=list(overrides))
    except Exception as e:  # noqa: BLE001 - Hydra's and OmegaConf's composition errors
        raise SystemExit(composition_error(e, config_name)) from None
    finally:
        GlobalHydra.instance().clear()
    return with_scale_defaults(cfg)


def with_scale_defaults(cfg: DictConfig) -> DictConfig:
    """``cfg`` with every key left at ``???`` set to its ``scales.<scale>`` value."""
    if cfg.scale not in cfg.scales:
        raise SystemExit(f"scale={cfg.scale!r}: choose one of {list(cfg.scales)}")
    for key, value in cfg.scales[cfg.scale].items():
        if key in cfg.keys() and OmegaConf.is_missing(cfg, key):
            cfg[key] = value
    return cfg


_KINDS = {"converted to Integer": "an integer", "converted to Float": "a number",
          "not a valid bool": "a boolean (true or false)"}


def composition_error(err: BaseException, config_name: str) -> str:
    """One line for a composition error of the study config ``config_name``."""
    cause = err.__cause__ if err.__cause__ is not None else err
    key = getattr(cause, "full_key", None)
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    if key and type(cause).__name__ in ("ConfigAttributeError", "ConfigKeyError"):
        schema = BeyondStudyConfig if config_name == BEYOND_CONFIG else AblationStudyConfig
        known = sorted(k for k in schema.__dataclass_fields__ if k != "scales")
        return (f"unknown key {key!r} (conf/study/{config_name}.yaml); known: {known}, "
                "train.<key>, eval.<key>")
    if key and type(cause).__name__ == "ValidationError":
        wanted = next((v for k, v in _KINDS.items() if k in str(cause)), None)
        value = getattr(cause, "value", None)
        if wanted:
            return f"{key}={value!r} is not {wanted} (conf/study/{config_name}.yaml)"
        return f"{key}={value!r}: {str(cause).splitlines()[0]}"
    return f"{text} (conf/study/{config_name}.yaml)"


def settings(cfg: DictConfig) -> dict:
    """The composed study config as a plain dict, without its ``scales`` table."""
    out = OmegaConf.to_container(cfg, resolve=True)
    out.pop("scales", None)
    return out
