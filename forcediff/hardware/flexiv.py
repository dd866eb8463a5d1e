"""Flexiv Rizon arm through ``flexivrdk`` 1.9.x (the last series supporting Rizon; wheels for
CPython 3.10 and 3.12).

:class:`FlexivArm` connects (clear faults, enable, wait operational), switches to
non-real-time Cartesian motion-force control with force control disabled on every axis
(pure motion) and velocity/acceleration limits, streams 10 Hz TCP pose targets, reads the
TCP pose and the dynamics-compensated external wrench, drives the suction valve on a
digital output (the RDK has no getter, so the last state is remembered) and stops the
robot on faults, exceptions, Ctrl-C and excessive force (the caller's
:class:`~forcediff.safety.ImpulseMonitor` decides; see :mod:`forcediff.hardware.robot_env`).

All conversions between RDK quantities (base frame, RDK TCP, w-first quaternions) and the
schema's (cabinet frame, forcediff TCP, x, y, z, w) go through
:class:`~forcediff.hardware.frames.RdkFrames`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from forcediff.hardware.frames import RdkFrames
from forcediff.schema import POSE_POS, POSE_QUAT, canonicalize_quat, suction_command

RDK_API_USED: dict[str, list[str]] = {
    "Robot": ["__init__", "fault", "ClearFault", "Enable", "operational", "SwitchMode",
              "SetForceControlAxis", "SendCartesianMotionForce", "states", "SetDigitalOutputs",
              "Stop"],
    "RobotStates": ["tcp_pose", "ext_wrench_in_tcp"],
    "Mode": ["NRT_CARTESIAN_MOTION_FORCE"],
}
"""Every flexivrdk name this adapter touches (checked against the stand-in and the record)."""


class RobotConnectionError(RuntimeError):
    """The arm could not be reached or brought to operational; names the serial number."""


class RobotFaultError(RuntimeError):
    """The arm reported a fault (or stopped being operational) during operation."""


def import_flexivrdk():
    """The real binding, with a clear error where it cannot be imported."""
    try:
        import flexivrdk
    except ImportError as e:
        import sys

        raise ImportError(
            f"flexivrdk is not importable under Python {sys.version_info.major}.{sys.version_info.minor}: "
            "install flexivrdk 1.9.x (wheels exist for CPython 3.10 and 3.12 only; 2.x dropped Rizon "
            "support), e.g. `pip install 'flexivrdk>=1.9,<2'` in a 3.12 environment") from e
    return flexivrdk


@dataclass
class ArmLimits:
    """Motion limits passed with every Cartesian command and the cabinet-frame workspace box."""

    max_linear_vel: float = 0.15
    """m/s."""
    max_angular_vel: float = 0.8
    """rad/s."""
    max_linear_acc: float = 0.8
    """m/s²."""
    max_angular_acc: float = 3.0
    """rad/s²."""
    workspace_min: tuple = (-0.30, -0.20, 0.0)
    """Lower corner of the allowed TCP box in the cabinet frame, m (targets are clipped)."""
    workspace_max: tuple = (0.55, 0.20, 0.30)

    def __post_init__(self):
        for k in ("max_linear_vel", "max_angular_vel", "max_linear_acc", "max_angular_acc"):
            if getattr(self, k) <= 0:
                raise ValueError(f"ArmLimits.{k} must be positive, got {getattr(self, k)}")
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise ValueError(f"ArmLimits.workspace_min {self.workspace_min} must be below "
                             f"workspace_max {self.workspace_max}")


@dataclass
class FlexivArm:
    """One Rizon arm. Call :meth:`connect` before use; use as a context manager to stop safely.

    Args:
        serial_number: e.g. ``"Rizon4-123456"``.
        frames: the installation's frames (cabinet-in-base, tool).
        valve_port: digital output driving the suction solenoid (None: valve driven elsewhere).
        limits: velocity / acceleration limits and the workspace box.
        network_interface_whitelist: IPv4 addresses of the host interfaces to try.
        operational_timeout_s: wait this long for ``operational()`` after ``Enable()``.
        rdk: the binding module (default: ``import flexivrdk``; tests pass the stand-in).
        sleep: sleep function (tests pass a fake clock's).
    """

    serial_number: str
    frames: RdkFrames = field(default_factory=RdkFrames)
    valve_port: int | None = 0
    limits: ArmLimits = field(default_factory=ArmLimits)
    network_interface_whitelist: list = field(default_factory=list)
    operational_timeout_s: float = 15.0
    clear_fault_timeout_s: int = 10
    rdk: object = None
    sleep: Callable[[float], None] = time.sleep

    def __post_init__(self):
        self.robot = None
        self.valve_on: bool = False
        self.stopped: bool = True
        self.stop_reason: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> "FlexivArm":
        rdk = self.rdk if self.rdk is not None else import_flexivrdk()
        self.rdk = rdk
        sn = self.serial_number
        try:
            self.robot = rdk.Robot(sn, list(self.network_interface_whitelist))
        except Exception as e:
            nics = self.network_interface_whitelist or "any"
            raise RobotConnectionError(
                f"cannot connect to Flexiv robot {sn!r} (interfaces {nics}): {e}") from e
        robot = self.robot
        try:
            if robot.fault():
                if not robot.ClearFault(self.clear_fault_timeout_s) or robot.fault():
                    raise RobotConnectionError(f"Flexiv robot {sn!r} has a fault that could not be "
                                               "cleared; power-cycle or check Flexiv Elements")
            robot.Enable()
            waited = 0.0
            while not robot.operational():
                if waited >= self.operational_timeout_s:
                    raise RobotConnectionError(
                        f"Flexiv robot {sn!r} not operational {self.operational_timeout_s:.0f} s after "
                        "Enable(): E-stop released? auto mode? brakes?")
                self.sleep(0.1)
                waited += 0.1
            robot.SwitchMode(rdk.Mode.NRT_CARTESIAN_MOTION_FORCE)
            robot.SetForceControlAxis([False] * 6)  # pure motion control on all axes
        except RobotConnectionError:
            raise
        except Exception as e:
            raise RobotConnectionError(f"Flexiv robot {sn!r}: start-up failed: {e}") from e
        self.stopped = False
        self.stop_reason = None
        return self

    def __enter__(self) -> "FlexivArm":
        return self.connect() if self.robot is None else self

    def __exit__(self, exc_type, exc, tb) -> None:
        reason = None if exc_type is None else ("Ctrl-C" if exc_type is KeyboardInterrupt
                                                else f"exception {exc_type.__name__}")
        self.stop(reason or "closed")

    # ------------------------------------------------------------------ io
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(tcp_pose (7,) float32 cabinet frame xyz + quat xyzw, wrench (6,) float32 TCP frame)."""
        st = self._robot().states()
        return (self.frames.rdk_to_schema_pose(st.tcp_pose),
                self.frames.rdk_to_schema_wrench(st.ext_wrench_in_tcp))

    def command(self, pose) -> list[float]:
        """Send one TCP pose target (7,) (cabinet frame, quat xyzw); returns the RDK pose sent.

        The position is clipped to the workspace box. Raises :class:`RobotFaultError` (after
        stopping) if the arm has a fault or the RDK rejects the command.
        """
        robot = self._robot()
        if self.stopped:
            raise RobotFaultError(f"Flexiv robot {self.serial_number!r} is stopped ({self.stop_reason})")
        p = np.asarray(pose, dtype=np.float64).copy()
        if p.shape != (7,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pose target must be 7 finite values (xyz + quat xyzw), got {p}")
        p[POSE_POS] = np.clip(p[POSE_POS], self.limits.workspace_min, self.limits.workspace_max)
        q = p[POSE_QUAT]
        p[POSE_QUAT] = canonicalize_quat(q / np.linalg.norm(q))
        if robot.fault():
            self.stop("fault")
            raise RobotFaultError(f"Flexiv robot {self.serial_number!r} reported a fault")
        target = self.frames.schema_to_rdk_pose(p)
        lim = self.limits
        try:
            robot.SendCartesianMotionForce(target, [0.0] * 6, [0.0] * 6, lim.max_linear_vel,
                                           lim.max_angular_vel, lim.max_linear_acc, lim.max_angular_acc)
        except Exception as e:
            self.stop(f"command rejected: {e}")
            raise RobotFaultError(f"Flexiv robot {self.serial_number!r} rejected a command: {e}") from e
        return target

    def set_valve(self, on: bool) -> None:
        """Drive the suction solenoid (no-op when unchanged; the RDK has no getter)."""
        on = suction_command(on)  # NaN refused: bool(NaN) is True
        if self.valve_port is None or on == self.valve_on:
            return
        self._robot().SetDigitalOutputs({int(self.valve_port): on})
        self.valve_on = on

    def stop(self, reason: str = "stop") -> None:
        """Stop the arm (holds position, mode IDLE). The valve keeps its state so that a held
        object is not dropped. Safe to call repeatedly and after a failed connect."""
        if self.robot is None or self.stopped:
            self.stopped = True
            self.stop_reason = self.stop_reason or reason
            return
        self.stopped = True
        self.stop_reason = reason
        try:
            self.robot.Stop()
        except Exception:  # the arm may be faulted already; nothing more to do
            pass

    def _robot(self):
        if self.robot is None:
            raise RobotConnectionError(f"Flexiv robot {self.serial_number!r}: not connected (call connect())")
        return self.robot
