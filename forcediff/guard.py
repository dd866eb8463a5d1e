"""The gentleness guard: a runtime filter between a policy and the robot that acts on force
before the impulse monitor's limit ends the episode.

Every control step the guard reads the environment's impulse monitor
(:class:`~forcediff.safety.ImpulseStatus` in ``info["impulse"]``: the running sums I_net and
I_peak) and its *load*

    r = max(I_net / I_NET_LIMIT, I_peak / I_PEAK_LIMIT)      (dimensionless, 1 = the limit)

and the direction the TCP pushes into the contact, from the measured wrench: the wrench is
the force the environment exerts *on* the end-effector in the TCP frame
(:mod:`forcediff.schema`), so in the cabinet frame the push direction is

    d = -R(q) F_tcp / ‖F_tcp‖            (q: the TCP orientation of ``tcp_pose``)

The commanded motion is the action's target position minus the measured TCP position,
Δ = a_pos - p (m, cabinet frame); only its component along d, c = Δ·d, is changed:

* r < ``start_fraction``: unchanged (the guard is the identity);
* ``start_fraction`` ≤ r < ``stop_fraction``: a push into the contact (c > 0) is scaled by
  (stop - r) / (stop - start), from 1 down to 0;
* ``stop_fraction`` ≤ r < ``reverse_fraction``: no push into the contact (c ≤ 0 kept);
* r ≥ ``reverse_fraction``: back off, c' = min(c, -``backoff_m``), until ``max_backoff_m``
  have been backed off since the load last fell below ``start_fraction`` (then hold, c' ≤ 0).

So the commanded displacement along d never grows (c' ≤ c), motion perpendicular to d, the
orientation and the suction command pass unchanged. Below ``min_force_n`` of measured wrench
force the direction is unknown and the guard passes the action unchanged. The fractions are
fractions of the one limit definition (:data:`forcediff.safety.I_NET_LIMIT`,
:data:`~forcediff.safety.I_PEAK_LIMIT`).

The same :class:`GentlenessGuard` runs in the simulator's rollout and on the arm
(``guard=`` of :func:`forcediff.rollout.run_episode`, which the deploy session passes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from forcediff.safety import I_NET_LIMIT, I_PEAK_LIMIT, WARNING_FRACTION, WRENCH_NOISE_FLOOR
from forcediff.schema import ACTION_POS, POSE_POS, POSE_QUAT

GUARD_START_FRACTION: float = 0.5
"""Load (fraction of the impulse limit) at which the guard starts to scale back, 0.5."""
GUARD_STOP_FRACTION: float = WARNING_FRACTION
"""Load at which a push into the contact is scaled to zero: the operator's warning, 0.8."""
GUARD_REVERSE_FRACTION: float = 0.9
"""Load at which the guard backs off, 0.9."""
GUARD_BACKOFF_M: float = 0.003
"""Commanded back-off per control step beyond the reverse fraction, m (3 cm/s at 10 Hz)."""
GUARD_MAX_BACKOFF_M: float = 0.03
"""Most back-off commanded before the load falls below the start fraction again, m."""
GUARD_MIN_FORCE_N: float = WRENCH_NOISE_FLOOR
"""Measured wrench force below which the push direction is not trusted, N (3.3)."""


@dataclass
class GuardConfig:
    """Thresholds of the gentleness guard (see the module docstring). Fractions are of the
    impulse limits (dimensionless), distances in m, forces in N."""

    enabled: bool = False
    start_fraction: float = GUARD_START_FRACTION
    stop_fraction: float = GUARD_STOP_FRACTION
    reverse_fraction: float = GUARD_REVERSE_FRACTION
    backoff_m: float = GUARD_BACKOFF_M
    max_backoff_m: float = GUARD_MAX_BACKOFF_M
    min_force_n: float = GUARD_MIN_FORCE_N

    def __post_init__(self):
        if not 0.0 <= self.start_fraction < self.stop_fraction <= self.reverse_fraction:
            raise ValueError("guard fractions must satisfy 0 <= start_fraction < stop_fraction <= "
                             f"reverse_fraction, got {self.start_fraction}, {self.stop_fraction}, "
                             f"{self.reverse_fraction}")
        for name in ("backoff_m", "max_backoff_m", "min_force_n"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"guard {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "GuardConfig":
        """A config block (``{enabled, start_fraction, ...}``; missing or null keys take the
        defaults above) -> a GuardConfig."""
        kw = {k: v for k, v in dict(cfg or {}).items() if v is not None}
        unknown = set(kw) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown guard setting(s) {sorted(unknown)}; known: "
                             f"{sorted(cls.__dataclass_fields__)}")
        return cls(**{k: (bool(v) if k == "enabled" else float(v)) for k, v in kw.items()})

    def as_dict(self) -> dict:
        return asdict(self)


def rotate(q_xyzw, v) -> np.ndarray:
    """Rotate vector ``v`` (3,) by the unit quaternion ``q`` (x, y, z, w): R(q) v."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q)
    u, w = q[:3], q[3]
    v = np.asarray(v, dtype=np.float64)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def push_direction(obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """(d, ‖F‖): the unit direction (cabinet frame) in which the TCP pushes into its contact,
    -R(q) F_tcp / ‖F_tcp‖, and the measured wrench force norm, N (d = 0 when F = 0)."""
    f_tcp = np.asarray(obs["wrench"], dtype=np.float64)[0:3]
    f_cab = rotate(np.asarray(obs["tcp_pose"])[POSE_QUAT], f_tcp)
    norm = float(np.linalg.norm(f_cab))
    return (-f_cab / norm if norm > 0 else np.zeros(3)), norm


def load_fraction(status) -> float:
    """r = max(I_net / I_NET_LIMIT, I_peak / I_PEAK_LIMIT) of an ImpulseStatus."""
    return max(float(status.i_net) / I_NET_LIMIT, float(status.i_peak) / I_PEAK_LIMIT)


class GentlenessGuard:
    """The guard of one episode (per-episode state: the back-off spent). Counters for the
    episode record: ``active_steps`` (the guard changed the action), ``reverse_steps``
    (it commanded a back-off)."""

    def __init__(self, cfg: GuardConfig | None = None):
        self.cfg = cfg if cfg is not None else GuardConfig(enabled=True)
        self.reset()

    def reset(self) -> None:
        self.backed_off_m = 0.0
        self.active_steps = 0
        self.reverse_steps = 0

    def scale(self, r: float) -> float:
        """Factor on a push into the contact at load ``r``: 1 below start, linear to 0 at stop."""
        c = self.cfg
        return float(np.clip((c.stop_fraction - r) / (c.stop_fraction - c.start_fraction), 0.0, 1.0))

    def filter(self, action, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        """The action (8,) to execute instead of ``action`` on observation ``obs`` (the one
        the action follows) with the env's ``info["impulse"]`` status."""
        status = info.get("impulse")
        if status is None:
            raise ValueError("the gentleness guard needs the environment's impulse monitor status "
                             "in info['impulse']")
        r = load_fraction(status)
        cfg = self.cfg
        if r < cfg.start_fraction:
            self.backed_off_m = 0.0
            return action
        d, f_norm = push_direction(obs)
        if f_norm < cfg.min_force_n:
            return action
        a = np.array(action, dtype=np.float64, copy=True)
        p = np.asarray(obs["tcp_pose"], dtype=np.float64)[POSE_POS]
        c = float(np.dot(a[ACTION_POS] - p, d))
        if r >= cfg.reverse_fraction:
            step = min(cfg.backoff_m, max(0.0, cfg.max_backoff_m - self.backed_off_m))
            new_c = min(c, -step)
            if new_c < c and step > 0:
                self.backed_off_m += step
                self.reverse_steps += 1
        else:
            new_c = c * self.scale(r) if c > 0 else c
        if new_c == c:
            return action
        self.active_steps += 1
        a[ACTION_POS] += (new_c - c) * d
        return a.astype(np.asarray(action).dtype)
