"""Teleoperation as an :class:`~forcediff.rollout.Agent`: an input device's normalised
velocities become incremental changes of the commanded TCP x, y, z and yaw (roll and pitch
stay level), with speed limits; buttons switch suction on (left) or release it (right).

Inputs (:class:`~forcediff.hardware.spacemouse.SpaceMouseInput`,
:class:`~forcediff.hardware.keyboard.KeyboardInput`) implement ``poll() -> TeleopCommand``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol

import numpy as np

from forcediff.schema import CONTROL_DT, POSE_POS, POSE_QUAT, make_action, quat_to_yaw


@dataclass
class TeleopCommand:
    """One poll of an input device.

    Attributes:
        velocity: (4,) normalised [-1, 1] rates of x, y, z (cabinet frame) and yaw.
        suction: True (switch on), False (release) or None (unchanged).
        end: None, or why the operator ends the episode: 'done' (keep the demo) or 'discard'.
    """

    velocity: np.ndarray
    suction: bool | None = None
    end: str | None = None


class TeleopInput(Protocol):
    def poll(self) -> TeleopCommand: ...


@dataclass
class TeleopLimits:
    """Speed limits of the commanded TCP and the workspace it is clipped to (cabinet frame)."""

    max_speed: float = 0.08
    """m/s at full deflection."""
    max_yaw_rate: float = 0.6
    """rad/s at full deflection."""
    deadzone: float = 0.08
    """Normalised deflections below this are ignored."""
    workspace_min: tuple = (-0.30, -0.20, 0.0)
    workspace_max: tuple = (0.55, 0.20, 0.30)
    max_lead: float = 0.03
    """The commanded position never runs further than this (m) ahead of the measured TCP,
    so that a blocked arm does not wind up a large command."""

    def __post_init__(self):
        if self.max_speed <= 0 or self.max_yaw_rate <= 0:
            raise ValueError("TeleopLimits.max_speed and max_yaw_rate must be positive")
        if not 0 <= self.deadzone < 1:
            raise ValueError(f"TeleopLimits.deadzone must be in [0, 1), got {self.deadzone}")


class TeleopAgent:
    """Agent driven by a person. ``act`` returns one action (1, 8) per control step.

    The commanded pose starts at the measured TCP pose of the episode's first observation.
    ``end_reason`` holds the operator's end request ('done' / 'discard'); the episode is ended
    by the caller (:func:`forcediff.hardware.teleop_session.run_teleop_episode`) or the env.
    """

    name = "teleop"
    version = "1"
    n_obs_steps = 1

    def __init__(self, device: TeleopInput, limits: TeleopLimits | None = None, dt: float = CONTROL_DT):
        self.device = device
        self.limits = limits or TeleopLimits()
        self.dt = dt
        self.reset(None)

    def reset(self, seed) -> None:
        self.pos: np.ndarray | None = None
        self.yaw = 0.0
        self.suction = False
        self.end_reason: str | None = None

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        lim = self.limits
        pose = np.asarray(obs_history["tcp_pose"][-1], dtype=np.float64)
        if self.pos is None:
            self.pos = pose[POSE_POS].copy()
            self.yaw = float(quat_to_yaw(pose[POSE_QUAT]))
        cmd = self.device.poll()
        v = np.clip(np.asarray(cmd.velocity, dtype=np.float64), -1.0, 1.0)
        v = np.where(np.abs(v) < lim.deadzone, 0.0, v)
        self.pos = self.pos + v[:3] * lim.max_speed * self.dt
        lead = self.pos - pose[POSE_POS]
        n = np.linalg.norm(lead)
        if n > lim.max_lead:
            self.pos = pose[POSE_POS] + lead * (lim.max_lead / n)
        self.pos = np.clip(self.pos, lim.workspace_min, lim.workspace_max)
        self.yaw = float((self.yaw + v[3] * lim.max_yaw_rate * self.dt + np.pi) % (2 * np.pi) - np.pi)
        if cmd.suction is not None:
            self.suction = bool(cmd.suction)
        if cmd.end is not None:
            self.end_reason = cmd.end
        return make_action(self.pos, self.yaw, self.suction)[None]
