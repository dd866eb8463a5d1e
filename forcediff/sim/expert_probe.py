"""Line probes: how far would the expert get along an insertion line? Simulated ahead.

The static corridor cost (:func:`~forcediff.sim.expert_geometry.corridor_cost`) ranks lines
by the clutter they sweep, but cannot see which pushes jam: packed rows against a wall, a
neighbour squeezing the wrist mount. A *probe* runs the expert's own push search (the same
candidates, force budget and scoring, :func:`~forcediff.sim.expert_motion.search`) chunk after chunk on a
copy of the state, for at most ``max_chunks`` chunks of 0.8 s, and reports the distance it
still had to go when it stopped (reached, stalled or out of time). The physics is
deterministic, so a probe that reaches the target is what executing that line does, up to the
measurement noise the expert sees. Nothing here moves the real episode: the state is restored
and so is every attribute of the expert the search touches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from forcediff.schema import quat_to_yaw
from forcediff.sim.expert_geometry import Line, Path, wrap
from forcediff.sim.expert_motion import search

PROBE_STALL: int = 3
"""A probe stops after this many chunks without 1 cm of progress (2.4 s)."""
PROBE_REACHED: float = 0.03
"""A probe that comes within this distance to go (m) counts as reaching the grasp."""
PROBE_YAW_SEP: float = math.radians(8.0)
"""Probed lines differ in yaw by at least this much (neighbouring lines sweep alike)."""
_SEARCH_STATE = ("cmd", "free_chunks", "last_label", "hist_net", "hist_peak", "path", "phase")


@dataclass(frozen=True)
class Probe:
    """Outcome of one probe."""

    to_go: float
    """Least distance to go along the probed path (m, :meth:`Path.to_go`)."""
    chunks: int
    """Chunks simulated."""
    reached: bool

    @property
    def key(self) -> tuple[float, int]:
        """Sort key, best first: closest approach, then fewest chunks."""
        return (round(self.to_go, 2), self.chunks)


def probe_path(expert, env, pose: np.ndarray, priv, path: Path, max_chunks: int) -> Probe:
    """Run ``expert``'s push search along ``path`` from the current state, on a copy.

    Args:
        expert: the :class:`~forcediff.sim.expert.ScriptedExpert` whose search is used.
        env: the unwrapped CabinetEnv (its state is restored afterwards).
        pose: TCP (x, y, yaw) now, m / rad.
        priv: the privileged observation now (object poses and tilts are read).
        path: the path to push along (e.g. retract, entry, insertion line).
        max_chunks: longest probe, chunks of 0.8 s.
    """
    saved = {k: _copy(getattr(expert, k)) for k in _SEARCH_STATE}
    n_trace, n_evals = len(expert.trace), expert.n_evals
    expert.phase, expert.path = "push", path
    best, stall, k = path.to_go(pose), 0, 0
    p = np.asarray(pose, dtype=np.float64).copy()
    state = {"xyz": np.asarray(priv["xyz"]), "tilt": np.asarray(priv["tilt"])}
    try:
        with env.lookahead():
            while k < max_chunks and best > PROBE_REACHED and stall < PROBE_STALL:
                cand = search(expert, env, p, state, False, None)
                last = env.simulate_ahead(cand.actions)[-1]
                k += 1
                tcp = last["tcp_pose"]
                p = np.array([tcp[0], tcp[1], float(quat_to_yaw(tcp[3:7]))])
                state = {"xyz": last["object_xyz"], "tilt": last["object_tilt"]}
                tg = path.to_go(p)
                if tg < best - 0.01:
                    best, stall = tg, 0
                else:
                    best = min(best, tg)
                    stall += 2 if cand.label == "relax" else 1
    finally:
        for key, v in saved.items():
            setattr(expert, key, v)
        del expert.trace[n_trace:]
        expert.n_probe_evals += expert.n_evals - n_evals
        expert.n_evals = n_evals
    return Probe(float(best), k, bool(best <= PROBE_REACHED))


def best_probed_line(expert, env, lines: list[Line], priv, prefix, start) -> Line | None:
    """The line to take among the ``expert.probe_lines`` first of ``lines`` (ranked best first)
    that lie at least :data:`PROBE_YAW_SEP` apart: the one whose probe (:func:`probe_path`)
    gets closest to the grasp (the first that reaches it wins; ties go to the ranking). None
    when fewer than two lines are picked or ``start`` is None.

    Args:
        expert: the :class:`~forcediff.sim.expert.ScriptedExpert` (its ``probe_lines``,
            ``probe_chunks`` and ``fast_step``; every probe run is counted in ``n_probes``).
        env: the unwrapped CabinetEnv.
        lines: candidate insertion lines, best first.
        priv: the privileged observation now.
        prefix: (x, y, yaw) waypoints the TCP passes through before each line's entry.
        start: the TCP (x, y, yaw) the probes start from, m / rad.
    """
    picks = []
    for ln in lines:
        if all(abs(wrap(ln.grasp.yaw - q.grasp.yaw)) >= PROBE_YAW_SEP for q in picks):
            picks.append(ln)
        if len(picks) == expert.probe_lines:
            break
    if len(picks) <= 1 or start is None:
        return None
    pose = np.asarray(start, dtype=np.float64)
    scored = []
    for i, ln in enumerate(picks):
        line_path = ln.path()
        path = Path([*prefix, *line_path.w]) if prefix else line_path
        extra = int(math.ceil((path.length - line_path.length) / expert.fast_step))
        pr = probe_path(expert, env, pose, priv, path, expert.probe_chunks + extra)
        scored.append((pr.key, i, ln))
        expert.n_probes += 1
        if pr.reached:
            break
    return min(scored)[2]


def _copy(v):
    return v.copy() if isinstance(v, np.ndarray) else v
