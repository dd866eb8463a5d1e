"""Structured (Hydra) configs of the session CLIs — ``experiments/teleop.py``,
``experiments/deploy.py``, ``experiments/real_eval.py`` — and the factory of the environment
they run on: ``robot=sim`` (the MuJoCo cabinet) or ``robot=flexiv`` (the arm, serial sensors
and camera, :func:`forcediff.hardware.config.build_flexiv_env`; ``flexiv.standin=true`` runs
the same code against the flexivrdk stand-in, for dry runs).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from forcediff.guard import GuardConfig
from forcediff.handoff import ExecutionConfig
from forcediff.hardware.config import FlexivConfig, build_flexiv_env


@dataclass
class SimConfig:
    sensor_noise: bool = True
    realtime: bool = True
    """Pace the simulator at 10 Hz when a person drives it."""


@dataclass
class TeleopConfig:
    robot: str = "sim"
    input: str = "keyboard"
    out: str = "data/teleop.zarr"
    n_demos: int = 1
    first_scene: int = 0
    """Demonstration i uses scene seed train_seed(first_scene + i)."""
    keep: str = "success"
    """Which episodes are recorded: 'success' (paper) or 'no_excessive_force'; an episode that
    exceeds a force limit or ends on a sensor fault is always ended and discarded."""
    max_steps: Optional[int] = None
    max_attempts: int = 0
    """Give up after this many attempts (0 = 3 x n_demos)."""
    spacemouse_device: Optional[str] = None
    max_speed: float = 0.08
    max_yaw_rate: float = 0.6
    view: bool = True
    flexiv: FlexivConfig = field(default_factory=FlexivConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self):
        _check_choice("robot", self.robot, ("sim", "flexiv"))
        _check_choice("input", self.input, ("keyboard", "spacemouse"))
        _check_choice("keep", self.keep, ("success", "no_excessive_force"))
        if self.n_demos < 1:
            raise ValueError(f"n_demos must be >= 1, got {self.n_demos}")


@dataclass
class PolicyRunConfig:
    """Settings shared by every command that runs a trained policy on a robot (deploy, real eval)."""

    device: str = "cpu"
    seed: int = 0
    overlap: bool = True
    """Overlap inference with execution (AsyncChunkAgent)."""
    lead_steps: Optional[int] = None
    num_inference_steps: Optional[int] = None
    inference_dtype: Optional[str] = None
    """Override the checkpoint's inference dtype: 'bfloat16' (persistent bf16 U-Net weights), 'int8'
    (int8 U-Net weights) or 'float32'."""
    compile: bool = False
    """torch.compile the policy's encoder and U-Net (the first chunk compiles)."""
    max_steps: Optional[int] = None
    guard: GuardConfig = field(default_factory=GuardConfig)
    """The gentleness guard (``guard.enabled=true``; thresholds as in :mod:`forcediff.guard`)."""
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    """Chunk hand-off (``execution.handoff=ensemble|blend``; with ``overlap``, in the async agent)."""
    flexiv: FlexivConfig = field(default_factory=FlexivConfig)
    sim: SimConfig = field(default_factory=lambda: SimConfig(realtime=False))


@dataclass
class DeployConfig(PolicyRunConfig):
    checkpoint: str = "???"
    robot: str = "sim"
    scene: int = 0
    """Evaluation scene index: seed eval_seed(scene)."""
    n_episodes: int = 1
    view: bool = False
    out: Optional[str] = None
    """If set, evaluation records are written there (same format as eval.py)."""

    def __post_init__(self):
        _check_choice("robot", self.robot, ("sim", "flexiv"))


@dataclass
class RealEvalConfig(PolicyRunConfig):
    checkpoints: list = field(default_factory=list)
    """Checkpoint paths; every policy runs on every scene."""
    robot: str = "flexiv"
    out: str = "outputs/real_eval"
    n_scenes: int = 40
    first_scene: int = 0
    resume: bool = True
    view: bool = True
    confirm: str = "terminal"
    """How the operator confirms outcomes: 'terminal', 'window' (y/n keys) or 'auto_yes' (tests)."""

    def __post_init__(self):
        _check_choice("robot", self.robot, ("sim", "flexiv"))
        _check_choice("confirm", self.confirm, ("terminal", "window", "auto_yes"))


def _check_choice(key: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{key}={value!r} is not one of {list(choices)}")


def register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="teleop", node=TeleopConfig)
    cs.store(name="deploy", node=DeployConfig)
    cs.store(name="real_eval", node=RealEvalConfig)


def to_dataclass(cfg, cls):
    """An OmegaConf node (or dict) -> a validated dataclass instance (runs __post_init__)."""
    from omegaconf import OmegaConf

    d = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    kw: dict[str, Any] = {}
    for f in cls.__dataclass_fields__.values():
        if f.name not in d:
            continue
        v = d[f.name]
        if f.name == "flexiv" and isinstance(v, dict):
            v = FlexivConfig(**v)
        elif f.name == "sim" and isinstance(v, dict):
            v = SimConfig(**v)
        elif f.name == "guard" and isinstance(v, dict):
            v = GuardConfig.from_mapping(v)
        elif f.name == "execution" and isinstance(v, dict):
            v = ExecutionConfig.from_mapping(v)
        kw[f.name] = v
    return cls(**kw)


# --------------------------------------------------------------------------------------
# Environments
# --------------------------------------------------------------------------------------
def build_sim_env(sim: SimConfig):
    from forcediff.sim.env import CabinetEnv

    return CabinetEnv(sensor_noise=sim.sensor_noise, render_size=(64, 64))


def build_env(robot: str, cfg, confirm=None, scene_prompt=None):
    """(env, Hardware or None) for ``robot`` ``sim`` (``cfg.sim``) or ``flexiv`` (``cfg.flexiv``)."""
    if robot == "sim":
        return build_sim_env(cfg.sim), None
    return build_flexiv_env(cfg.flexiv, confirm=confirm, scene_prompt=scene_prompt)
