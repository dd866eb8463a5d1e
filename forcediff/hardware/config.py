"""Opening the robot: the arm, serial sensors and camera of ``robot=flexiv`` from their
settings (:class:`FlexivConfig`), as one :class:`~forcediff.hardware.robot_env.RealCabinetEnv`
and the :class:`Hardware` that releases them. ``standin=true`` runs the same code against the
flexivrdk stand-in, an emulated sensor board on a pty and a synthetic camera (dry runs without
a robot). The sessions that use it (teleoperation, deployment, real evaluation) live in
:mod:`forcediff.sessions`.
"""

from __future__ import annotations

import os
import tty
from dataclasses import dataclass, field
from typing import Optional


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
