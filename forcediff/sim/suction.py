"""Suction cup at the TCP: seal test, weld hold with a pull-force limit, line pressure.

* Pressure (kPa gauge) relaxes first-order toward: 0 (atmospheric) with suction off;
  ``open_kpa`` (a small leak vacuum, above the −6.9 kPa grasp threshold) with suction on and
  no seal; ``sealed_kpa`` when sealed.
* The cup seals only when it sits on a face of an object, aligned (docs/sim.md): on a box,
  the cup centre at most ``seal_gap`` from a vertical face, at least ``face_margin`` inside
  its edges, facing it within ``align_deg``; on an upright can, the cup's approach line
  passing within ``axis_tol`` of the can's axis and the cup at most ``seal_gap`` from its
  surface. Any object can be held.
* A sealed cup holds the object with a weld equality (its pose relative to the end-effector
  at the moment of sealing) until the weld's force, low-passed over ``hold_tau`` (50 ms),
  exceeds ``hold_force`` (the seal breaks, the pressure rises back toward atmospheric; no
  re-seal for ``reseal_delay``) or suction is switched off (the object drops).

  Why low-passed: a suction cup fails when a pull is *sustained* long enough for the lip to
  peel and air to leak in (the lip's compliance and the evacuated volume buffer a transient),
  not on a single 5 ms physics-step spike. The weld constraint force of one step is also a
  solver artefact of contact impacts (an object in tow hitting a neighbour reads tens of N
  for one step). So the break criterion is a first-order average of the weld force (time
  constant ``hold_tau``), a jerk still breaks the seal when it lasts a few tens of ms
  (a 3x ``hold_force`` pull breaks it after ≈ 20 ms), and a steady pull above ``hold_force``
  always does. The force-safety limits (26 N / 6 N over 0.8 s) are unrelated and untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np


@dataclass
class SuctionConfig:
    """Suction parameters (SI, pressures in kPa gauge)."""

    sealed_kpa: float = -60.0
    open_kpa: float = -2.0
    tau_evacuate: float = 0.05
    """Time constant of the pressure drop after sealing, s."""
    tau_vent: float = 0.08
    """Time constant of the rise after release or a broken seal, s."""
    hold_force: float = 8.0
    """Largest (low-passed) force the weld transmits before the seal breaks, N (≈2 cm cup)."""
    hold_tau: float = 0.05
    """Time constant (s) of the first-order low-pass on the weld force that the seal-break
    test judges (0 = judge every physics step's force, the old behaviour)."""
    seal_gap: float = 0.006
    """Largest distance cup centre -> face that still seals, m."""
    max_penetration: float = 0.006
    face_margin: float = 0.008
    """Cup centre must lie this far inside a box face's edges, m."""
    align_deg: float = 20.0
    axis_tol: float = 0.004
    """Approach line within this distance of a can's axis, m."""
    max_tilt_deg: float = 20.0
    reseal_delay: float = 0.5
    weld_solref: tuple[float, float] = (0.01, 1.0)


@dataclass
class SuctionState:
    """Everything the suction model carries between physics steps (copyable)."""

    pressure: float = 0.0
    held: int = -1
    """Index of the held object (0 = target), -1 if none."""
    reseal_after: float = -1.0
    """Simulation time (s) before which no new seal forms."""
    relpose: np.ndarray | None = None
    """(7,) weld relative pose (pos + quat wxyz) of the held object, for state restore."""
    pull: float = 0.0
    """Low-passed weld force of the held object, N (what the seal-break test judges)."""

    def copy(self) -> "SuctionState":
        return replace(self, relpose=None if self.relpose is None else self.relpose.copy())


class Suction:
    """Suction model bound to one compiled model.

    Args:
        model: model with weld equalities ``suction{i}`` (ee -> obj{i}) for every object.
        object_shapes: per object "can" or "box".
        object_half: (n, 3) half extents (radius for cans) per object, m.
        cfg: parameters.
    """

    def __init__(self, model: mujoco.MjModel, object_shapes, object_half, cfg=None):
        self.model = model
        self.cfg = cfg or SuctionConfig()
        self.n = len(object_shapes)
        self.is_can = np.array([s == "can" for s in object_shapes])
        self.half = np.asarray(object_half, dtype=np.float64)
        self.ee_body = model.body("ee").id
        self.obj_body = np.array([model.body(f"obj{i}").id for i in range(self.n)])
        self.eq_ids = np.array([model.equality(f"suction{i}").id for i in range(self.n)])
        self.state = SuctionState()

    # ----------------------------------------------------------------------------------
    def reset(self, data) -> None:
        self.state = SuctionState()
        data.eq_active[self.eq_ids] = 0

    def restore(self, state: SuctionState, data) -> None:
        """Restore a copied state (``data.eq_active`` is part of MuJoCo's own state)."""
        self.state = state.copy()
        if state.held >= 0 and state.relpose is not None:
            self.model.eq_data[self.eq_ids[state.held], 3:10] = state.relpose

    @property
    def sealed(self) -> bool:
        return self.state.held >= 0

    def find_seal(self, data) -> int:
        """Index of the object the cup would seal on now, or -1."""
        c = self.cfg
        tcp = data.xpos[self.ee_body]
        a = data.xmat[self.ee_body].reshape(3, 3)[:, 0]  # cup axis = x_tcp
        pos = data.xpos[self.obj_body]
        near = np.flatnonzero(np.linalg.norm(pos[:, :2] - tcp[:2], axis=1) < 0.08)
        cos_align = math.cos(math.radians(c.align_deg))
        cos_tilt = math.cos(math.radians(c.max_tilt_deg))
        for i in near:
            R = data.xmat[self.obj_body[i]].reshape(3, 3)
            if R[2, 2] < cos_tilt:
                continue
            local = R.T @ (tcp - pos[i])
            hz = self.half[i, 2]
            if abs(local[2]) > hz - c.face_margin:
                continue
            if self.is_can[i]:
                r = self.half[i, 0]
                d_axis = tcp[:2] - pos[i, :2]
                a_h = a[:2] / max(np.linalg.norm(a[:2]), 1e-9)
                along = -float(d_axis @ a_h)  # axis lies ahead of the cup along a_h
                perp = abs(float(d_axis[0] * a_h[1] - d_axis[1] * a_h[0]))
                gap = float(np.linalg.norm(d_axis)) - r
                if along > 0 and perp <= c.axis_tol and -c.max_penetration <= gap <= c.seal_gap:
                    return int(i)
            else:
                a_local = R.T @ a
                for ax in (0, 1):
                    for sgn in (1.0, -1.0):
                        # face with outward normal sgn * e_ax; the cup must face it (a·n < 0)
                        if -sgn * a_local[ax] < cos_align:
                            continue
                        gap = sgn * local[ax] - self.half[i, ax]
                        other = 1 - ax
                        if (-c.max_penetration <= gap <= c.seal_gap
                                and abs(local[other]) <= self.half[i, other] - c.face_margin):
                            return int(i)
        return -1

    def _weld_force(self, data) -> float:
        eq = self.eq_ids[self.state.held]
        rows = np.flatnonzero((data.efc_type[:data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
                              & (data.efc_id[:data.nefc] == eq))
        if len(rows) < 3:
            return 0.0
        return float(np.linalg.norm(data.efc_force[rows[:3]]))

    def _attach(self, data, i: int) -> None:
        b1, b2 = self.ee_body, self.obj_body[i]
        R1 = data.xmat[b1].reshape(3, 3)
        relpos = R1.T @ (data.xpos[b2] - data.xpos[b1])
        q1_inv = np.zeros(4)
        mujoco.mju_negQuat(q1_inv, data.xquat[b1])
        relquat = np.zeros(4)
        mujoco.mju_mulQuat(relquat, q1_inv, data.xquat[b2])
        relpose = np.concatenate([relpos, relquat])
        eq = self.eq_ids[i]
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:10] = relpose
        self.model.eq_data[eq, 10] = 1.0
        data.eq_active[eq] = 1
        self.state.held = int(i)
        self.state.relpose = relpose
        self.state.pull = 0.0

    def _detach(self, data) -> None:
        if self.state.held >= 0:
            data.eq_active[self.eq_ids[self.state.held]] = 0
        self.state.held = -1
        self.state.relpose = None
        self.state.pull = 0.0

    def step(self, data, command: bool, dt: float) -> None:
        """Advance the suction model by one physics step (call before ``mj_step``)."""
        c, s = self.cfg, self.state
        if not command:
            self._detach(data)
        elif s.held >= 0:
            f = self._weld_force(data)
            a = 1.0 if c.hold_tau <= 0 else 1.0 - math.exp(-dt / c.hold_tau)
            s.pull += a * (f - s.pull)
            if s.pull > c.hold_force:
                self._detach(data)
                s.reseal_after = float(data.time) + c.reseal_delay
        elif data.time >= s.reseal_after:
            i = self.find_seal(data)
            if i >= 0:
                self._attach(data, i)
        if not command:
            target, tau = 0.0, c.tau_vent
        elif s.held >= 0:
            target, tau = c.sealed_kpa, c.tau_evacuate
        else:
            target, tau = c.open_kpa, c.tau_vent
        s.pressure = target + (s.pressure - target) * math.exp(-dt / tau)
