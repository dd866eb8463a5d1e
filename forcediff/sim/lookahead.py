"""The planner interface of the cabinet simulator: snapshot and restore its state, and simulate
control periods ahead without the episode's bookkeeping (the scripted expert's lookahead, its
line probes, pre-training's pushes). :class:`LookaheadMixin` is mixed into
:class:`~forcediff.sim.env.CabinetEnv`; it works on the env's MuJoCo model and data, its drive
(set-point, target, suction command), its suction and its contact sensors."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

from forcediff.safety import net_force, peak_taxel_force
from forcediff.sim.suction import SuctionState


@dataclass
class SimState:
    """A full snapshot for lookahead: restore with :meth:`CabinetEnv.set_state`."""

    physics: mujoco.MjData
    """A copy of the full MjData (mj_copyData: state, warm start, sleep state)."""
    setpoint: np.ndarray
    target: np.ndarray
    command: bool
    suction: SuctionState
    extra: dict = field(default_factory=dict)


class LookaheadMixin:
    """``get_state`` / ``set_state`` / ``lookahead`` / ``simulate_ahead`` of
    :class:`~forcediff.sim.env.CabinetEnv` (see its module docstring, "Planner interface").

    They use the env's ``model``, ``data``, ``suction``, ``sensors`` and ``obj_body`` and its
    drive: ``_setpoint``, ``_target`` and ``_command`` (the state a snapshot holds besides the
    physics), ``_parse_action``, ``_run_period``, ``_tcp_pose``, ``_tilts`` and
    ``_last_clipped``."""

    def get_state(self) -> SimState:
        """Full copy of the simulation state (physics, set-point, suction)."""
        m, d = self.model, self.data
        buf = mujoco.MjData(m)
        mujoco.mj_copyData(buf, m, d)
        return SimState(buf, self._setpoint.copy(), self._target.copy(), self._command,
                        self.suction.state.copy())

    def set_state(self, state: SimState) -> None:
        """Restore a :meth:`get_state` snapshot (the episode clock and monitor are untouched)."""
        m, d = self.model, self.data
        mujoco.mj_copyData(d, m, state.physics)
        self._setpoint = state.setpoint.copy()
        self._target = state.target.copy()
        self._command = state.command
        self.suction.restore(state.suction, d)

    @contextlib.contextmanager
    def lookahead(self):
        """``with env.lookahead(): env.simulate_ahead(...)`` restores the state afterwards."""
        snap = self.get_state()
        try:
            yield snap
        finally:
            self.set_state(snap)

    def simulate_ahead(self, actions, objects: bool = True) -> list[dict]:
        """Simulate one control period per action (k, 8) or (8,) — physics only.

        No rendering, noise, monitor update, episode clock or success bookkeeping. The
        physics state *is* advanced: wrap in :meth:`lookahead` or restore with set_state.

        Returns:
            One dict per action: ``wrench`` (6,), ``tactile`` (2, 49, 3) (noise-free means
            over the period), ``f_net``, ``f_peak`` (N, instantaneous: this period's mean),
            ``tcp_pose`` (7,), ``pressure`` (kPa), ``held`` (object index or -1),
            ``clipped`` and, with ``objects``, ``object_xyz`` (n, 3) and ``object_tilt`` (n,).
        """
        acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        out = []
        for a in acts:
            self._target, self._command = self._parse_action(a)
            self._run_period(record=False)
            wrench, tactile = self.sensors.period_means()
            r = {"wrench": wrench, "tactile": tactile, "f_net": float(net_force(wrench)),
                 "f_peak": float(peak_taxel_force(tactile)), "tcp_pose": self._tcp_pose(),
                 "pressure": float(self.suction.state.pressure),
                 "held": int(self.suction.state.held), "clipped": self._last_clipped}
            if objects:
                r["object_xyz"] = self.data.xpos[self.obj_body].copy()
                r["object_tilt"] = self._tilts()
            out.append(r)
        return out
