"""Structured (Hydra) configs of the hardware CLIs — ``experiments/teleop.py``,
``experiments/deploy.py``, ``experiments/real_eval.py`` — and the factory that builds the
environment they run on: ``robot=sim`` (the MuJoCo cabinet) or ``robot=flexiv`` (the arm,
serial sensors and camera; ``flexiv.standin=true`` runs the same code against the flexivrdk
stand-in, an emulated sensor board on a pty and a synthetic camera, for dry runs).
"""

from __future__ import annotations

import os
import tty
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore


@dataclass
class FlexivConfig:
    serial_number: str = "Rizon4-123456"
    network_interface_whitelist: list = field(default_factory=list)
    frames_file: Optional[str] = None
    """JSON written by ``python -m forcediff.hardware.frames calibrate``; None = identity
    cabinet frame (only sensible with the stand-in)."""
    valve: str = "robot"
    """'robot' (solenoid on a robot digital output) or 'serial' (on the sensor board)."""
    valve_port: int = 0
    max_linear_vel: float = 0.15
    max_angular_vel: float = 0.8
    max_linear_acc: float = 0.8
    max_angular_acc: float = 3.0
    sensor_port: str = "/dev/ttyACM0"
    sensor_baudrate: int = 1_000_000
    sensor_timeout_s: float = 0.5
    calibration_file: Optional[str] = None
    camera_source: str = "0"
    """OpenCV source: a device index ('0') or a path / URL."""
    camera_crop: Optional[list] = None
    """[x, y, w, h] pixel box before resizing to 128 x 128; None = centred square."""
    standin: bool = False

    def __post_init__(self):
        if self.valve not in ("robot", "serial"):
            raise ValueError(f"flexiv.valve must be 'robot' or 'serial', got {self.valve!r}")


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
    """Override the checkpoint's inference dtype: 'bfloat16' (≈ 2.9x faster chunks on CPU) or 'float32'."""
    compile: bool = False
    """torch.compile the policy's encoder and U-Net (the first chunk compiles)."""
    max_steps: Optional[int] = None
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
        kw[f.name] = v
    return cls(**kw)


# --------------------------------------------------------------------------------------
# Environments
# --------------------------------------------------------------------------------------
class Hardware:
    """Everything opened for ``robot=flexiv``; :meth:`close` releases it all (arm stopped first)."""

    def __init__(self):
        self.parts: list = []

    def add(self, part, close=None):
        self.parts.append((part, close))
        return part

    def close(self) -> None:
        for part, close in reversed(self.parts):
            try:
                (close or part.close)()
            except Exception:  # noqa: BLE001 - release the rest regardless
                pass
        self.parts.clear()


def build_sim_env(sim: SimConfig):
    from forcediff.sim.env import CabinetEnv

    return CabinetEnv(sensor_noise=sim.sensor_noise, render_size=(64, 64))


def build_flexiv_env(fc: FlexivConfig, confirm=None, scene_prompt=None):
    """(RealCabinetEnv, Hardware) for ``robot=flexiv``."""
    from forcediff.hardware.calibration import SensorCalibration
    from forcediff.hardware.camera import Camera, SyntheticCamera
    from forcediff.hardware.devices import SuctionUnit, TactileArrays
    from forcediff.hardware.flexiv import ArmLimits, FlexivArm
    from forcediff.hardware.frames import RdkFrames
    from forcediff.hardware.robot_env import RealCabinetEnv
    from forcediff.hardware.serial_reader import SerialReader

    hw = Hardware()
    try:
        cal = (SensorCalibration.load(fc.calibration_file) if fc.calibration_file
               else SensorCalibration.default())
        frames = RdkFrames.load(fc.frames_file) if fc.frames_file else RdkFrames()
        rdk, port, camera = None, fc.sensor_port, None
        if fc.standin:
            from forcediff.hardware import _flexivrdk_standin as rdk
            from forcediff.hardware.emulator import DeviceEmulator

            rdk.SIM.sim_available.add(fc.serial_number)
            # start the stand-in arm at the home pose of this installation's frames
            from forcediff.task import HOME_POSE

            rdk.SIM.sim_initial_pose = list(frames.schema_to_rdk_pose(HOME_POSE))
            master, slave = os.openpty()
            tty.setraw(slave)
            emu = DeviceEmulator(master, calibration=cal, rate_hz=100.0, noise_n=0.05).start()
            hw.add(emu, close=lambda: (emu.stop(), os.close(master), os.close(slave)))
            port = os.ttyname(slave)
            camera = hw.add(SyntheticCamera())
        limits = ArmLimits(fc.max_linear_vel, fc.max_angular_vel, fc.max_linear_acc, fc.max_angular_acc)
        arm = FlexivArm(fc.serial_number, frames=frames, limits=limits,
                        valve_port=fc.valve_port if fc.valve == "robot" else None,
                        network_interface_whitelist=list(fc.network_interface_whitelist), rdk=rdk)
        reader = hw.add(SerialReader(port, baudrate=fc.sensor_baudrate,
                                     timeout_s=fc.sensor_timeout_s).start())
        tactile = TactileArrays(reader, cal)
        suction = SuctionUnit(reader, cal, valve_on_serial=fc.valve == "serial")
        tactile.wait_ready()
        suction.wait_ready()
        if camera is None:
            src = int(fc.camera_source) if str(fc.camera_source).isdigit() else fc.camera_source
            camera = hw.add(Camera(src, crop=tuple(fc.camera_crop) if fc.camera_crop else None).start())
        arm.connect()
        hw.add(arm, close=lambda: arm.stop("closed"))
        env = RealCabinetEnv(arm, tactile, suction, camera, confirm=confirm, scene_prompt=scene_prompt)
        return env, hw
    except BaseException:
        hw.close()
        raise
