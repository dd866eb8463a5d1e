"""A stand-in for the ``flexivrdk`` 1.9.x binding, for tests and dry runs without an arm.

Its public class, method and attribute names and argument lists (names, order, defaults)
are a subset of the real binding's, checked against ``_flexivrdk_api.json`` (recorded from
the real wheel by ``scripts/record_flexivrdk_api.py``) in ``tests/test_hardware_flexiv.py``.
Behaviour is a small kinematic model: the TCP moves toward the last Cartesian target at the
commanded maximum linear velocity; a fault can be scheduled; an external wrench can be
supplied as a function of the TCP pose. Everything that is not part of the real API lives on
the module-level :data:`SIM` object (names starting ``sim_``), never on the RDK classes.

Poses are RDK-ordered ``[x, y, z, qw, qx, qy, qz]`` in the base frame, as in the real binding.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__version__ = "1.9.4.1-standin"


class _Enum:
    """pybind11-style enum value: ``.name``, ``.value``, comparable and hashable."""

    def __init__(self, value):
        self._value = int(value)

    @property
    def name(self):
        for k, v in type(self).__dict__.items():
            if isinstance(v, _Enum) and v._value == self._value:
                return k
        return "???"

    @property
    def value(self):
        return self._value

    def __eq__(self, other):
        return type(other) is type(self) and other._value == self._value

    def __hash__(self):
        return hash((type(self).__name__, self._value))

    def __repr__(self):
        return f"<{type(self).__name__}.{self.name}: {self._value}>"


class Mode(_Enum):
    pass


for _n, _v in {"UNKNOWN": 0, "IDLE": 1, "NRT_JOINT_IMPEDANCE": 4, "NRT_JOINT_POSITION": 6,
               "NRT_PLAN_EXECUTION": 7, "NRT_PRIMITIVE_EXECUTION": 8,
               "NRT_CARTESIAN_MOTION_FORCE": 10, "NRT_SUPER_PRIMITIVE": 11}.items():
    setattr(Mode, _n, Mode(_v))


class RobotStates:
    """Value copy of the robot's states (subset of the real fields)."""

    def __init__(self) -> None:
        self._tcp_pose = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        self._ext_wrench_in_tcp = [0.0] * 6
        self._ext_wrench_in_world = [0.0] * 6

    @property
    def tcp_pose(self):
        return list(self._tcp_pose)

    @tcp_pose.setter
    def tcp_pose(self, arg0):
        self._tcp_pose = [float(v) for v in arg0]

    @property
    def ext_wrench_in_tcp(self):
        return list(self._ext_wrench_in_tcp)

    @ext_wrench_in_tcp.setter
    def ext_wrench_in_tcp(self, arg0):
        self._ext_wrench_in_tcp = [float(v) for v in arg0]

    @property
    def ext_wrench_in_world(self):
        return list(self._ext_wrench_in_world)

    @ext_wrench_in_world.setter
    def ext_wrench_in_world(self, arg0):
        self._ext_wrench_in_world = [float(v) for v in arg0]


@dataclass
class _SimWorld:
    """Stand-in world shared by every Robot instance (reset with :meth:`sim_reset`)."""

    sim_available: set = field(default_factory=lambda: {"Rizon4-SIM001"})
    sim_clock: Callable[[], float] = time.monotonic
    sim_initial_pose: list = field(default_factory=lambda: [0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])
    sim_fault_at: float | None = None
    """Clock time at which a fault appears (None: never)."""
    sim_fault_clearable: bool = True
    sim_wrench_fn: Callable[[np.ndarray], np.ndarray] | None = None
    """(RDK pose (7,)) -> external wrench in the RDK TCP frame (6,)."""
    sim_log: list = field(default_factory=list)
    """(method, args) of every state-changing call, in order."""
    sim_digital_outputs: dict = field(default_factory=dict)
    sim_robot: "Robot | None" = None

    def sim_reset(self) -> None:
        self.__init__()


SIM = _SimWorld()


class Robot:
    """Main interface to control the robot (subset of flexivrdk 1.9.x ``Robot``)."""

    def __init__(self, robot_sn, network_interface_whitelist=[], verbose=True, lite=False):  # noqa: B006
        if "-" not in robot_sn:
            raise ValueError(f"[flexiv::rdk::Robot] Invalid format of robot serial number: {robot_sn}")
        if not robot_sn.replace(" ", "").startswith("Rizon"):
            raise RuntimeError(f"Product model [{robot_sn.split('-')[0]}] is not supported")
        if robot_sn not in SIM.sim_available:
            raise RuntimeError(f"[flexiv::rdk::Robot] Failed to establish connection with {robot_sn}")
        self._sn = robot_sn
        self._enabled = False
        self._mode = Mode.IDLE
        self._fault = False
        self._pose = np.asarray(SIM.sim_initial_pose, dtype=np.float64)
        self._target = self._pose.copy()
        self._max_vel = 0.5
        self._t = SIM.sim_clock()
        self._force_axes = None
        SIM.sim_robot = self
        SIM.sim_log.append(("__init__", (robot_sn,)))

    # ---------------------------------------------------------------- internal model
    def _advance(self) -> None:
        now = SIM.sim_clock()
        dt, self._t = max(0.0, now - self._t), now
        if SIM.sim_fault_at is not None and now >= SIM.sim_fault_at and not self._fault:
            self._fault = True
            self._mode = Mode.IDLE
            SIM.sim_fault_at = None
        if self._fault or not self._enabled or self._mode != Mode.NRT_CARTESIAN_MOTION_FORCE:
            return
        d = self._target[:3] - self._pose[:3]
        dist = np.linalg.norm(d)
        step = self._max_vel * dt
        self._pose[:3] = self._target[:3] if dist <= step else self._pose[:3] + d * (step / dist)
        self._pose[3:] = self._target[3:]

    # ---------------------------------------------------------------- real API subset
    def fault(self):
        self._advance()
        return self._fault

    def ClearFault(self, timeout_sec=30):
        SIM.sim_log.append(("ClearFault", (timeout_sec,)))
        if SIM.sim_fault_clearable:
            self._fault = False
            return True
        return False

    def Enable(self):
        if self._fault:
            raise RuntimeError("[flexiv::rdk::Robot::Enable] robot has fault")
        SIM.sim_log.append(("Enable", ()))
        self._enabled = True

    def operational(self):
        self._advance()
        return self._enabled and not self._fault

    def connected(self):
        return True

    def mode(self):
        return self._mode

    def SwitchMode(self, mode):
        if not self.operational():
            raise RuntimeError("[flexiv::rdk::Robot::SwitchMode] robot is not operational")
        SIM.sim_log.append(("SwitchMode", (mode.name,)))
        self._mode = mode

    def SetForceControlAxis(self, enabled_axes, max_linear_vel=[1.0, 1.0, 1.0]):  # noqa: B006
        if self._mode != Mode.NRT_CARTESIAN_MOTION_FORCE:
            raise RuntimeError("[flexiv::rdk::Robot::SetForceControlAxis] wrong control mode")
        if len(enabled_axes) != 6:
            raise ValueError("enabled_axes must have 6 entries")
        SIM.sim_log.append(("SetForceControlAxis", (list(enabled_axes),)))
        self._force_axes = list(enabled_axes)

    def SendCartesianMotionForce(self, pose, wrench=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # noqa: B006
                                 velocity=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], max_linear_vel=0.5,  # noqa: B006
                                 max_angular_vel=1.0, max_linear_acc=2.0, max_angular_acc=5.0):
        self._advance()
        if min(max_linear_vel, max_angular_vel, max_linear_acc, max_angular_acc) <= 0:
            raise ValueError("[flexiv::rdk::Robot::SendCartesianMotionForce] limits must be positive")
        if self._mode != Mode.NRT_CARTESIAN_MOTION_FORCE:
            raise RuntimeError("[flexiv::rdk::Robot::SendCartesianMotionForce] wrong control mode")
        if self._fault or not self._enabled:
            raise RuntimeError("[flexiv::rdk::Robot::SendCartesianMotionForce] robot is not operational")
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (7,):
            raise ValueError("pose must have 7 entries")
        SIM.sim_log.append(("SendCartesianMotionForce", (list(p), max_linear_vel)))
        self._target = p.copy()
        self._max_vel = float(max_linear_vel)

    def states(self):
        self._advance()
        s = RobotStates()
        s.tcp_pose = self._pose.tolist()
        if SIM.sim_wrench_fn is not None:
            s.ext_wrench_in_tcp = list(np.asarray(SIM.sim_wrench_fn(self._pose.copy()), dtype=float))
        return s

    def SetDigitalOutputs(self, digital_outputs):
        for port, value in digital_outputs.items():
            if not 0 <= int(port) <= 17:
                raise ValueError(f"digital output port {port} outside [0, 17]")
            SIM.sim_digital_outputs[int(port)] = bool(value)
        SIM.sim_log.append(("SetDigitalOutputs", (dict(digital_outputs),)))

    def Stop(self):
        self._advance()
        SIM.sim_log.append(("Stop", ()))
        self._target = self._pose.copy()
        self._mode = Mode.IDLE
