"""Sampling-based lookahead for the scripted expert: candidate 0.8 s motions, simulated on a
copy of the state (``env.lookahead()`` + ``env.simulate_ahead``), scored by progress along a
reference path minus force and tilt penalties.

The physics is deterministic, so the simulated chunk is exactly what ``env.step`` will then
execute (only the measured signals add noise): force limits are checked on the predicted
noise-free forces plus a noise margin, with the impulse monitor's 0.8 s window continued from
the forces of the chunk executed before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from forcediff.safety import F_NET, F_PEAK
from forcediff.schema import make_action
from forcediff.sim.expert_geometry import Path, wrap

WINDOW: int = 8
"""Samples in the impulse monitor's window (δt_react x 10 Hz)."""


@dataclass(frozen=True)
class Limits:
    """Force budget of a candidate chunk, as fractions of the paper's thresholds.

    ``avg`` caps the monitor's window average (the warning shows at 0.8); ``now`` caps the
    instantaneous force (above 1.0 a step counts toward failed reactions); ``soft`` is where
    the penalty starts. ``net_margin`` / ``peak_margin`` (N) cover the measurement noise.
    """

    avg: float = 0.70
    now: float = 0.85
    soft: float = 0.45
    net_margin: float = 1.0
    peak_margin: float = 0.5
    max_tilt: float = 0.30
    """Largest object tilt (rad) a candidate may cause."""


@dataclass
class Candidate:
    """One candidate chunk and its predicted outcome."""

    label: str
    end: np.ndarray
    """(x, y, yaw) commanded at the end of the chunk."""
    actions: np.ndarray | None = None
    pred: list | None = None
    score: float = -math.inf
    progress: float = 0.0
    feasible: bool = False
    violation: float = 0.0
    f_net: np.ndarray | None = None
    f_peak: np.ndarray | None = None
    held: int = -1
    shove: float = 0.0
    accept: float = math.inf
    """Progress (m) above which the search executes this candidate without trying the rest."""


def chunk_actions(start: np.ndarray, end: np.ndarray, z: float, suction: bool,
                  k: int = WINDOW) -> np.ndarray:
    """k actions moving the commanded (x, y, yaw) linearly from ``start`` to ``end``, (k, 8)."""
    out = np.empty((k, 8), dtype=np.float32)
    d = np.array([end[0] - start[0], end[1] - start[1], wrap(end[2] - start[2])])
    for j in range(k):
        f = (j + 1) / k
        p = start + f * d
        out[j] = make_action([p[0], p[1], z], p[2], suction)
    return out


def evaluate(env, cand: Candidate, path: Path, pose0: np.ndarray, hist_net: np.ndarray,
             hist_peak: np.ndarray, tilt0: np.ndarray, limits: Limits,
             want_held: int | None = None, lateral_weight: float = 1.5,
             obj0: np.ndarray | None = None, shove_weight: float = 1.5) -> Candidate:
    """Simulate ``cand.actions`` on a copy of the state and score it in place.

    Args:
        env: the (unwrapped) CabinetEnv.
        path: the reference path; progress = to_go(before) - to_go(after), m.
        pose0: current TCP (x, y, yaw).
        hist_net, hist_peak: the last WINDOW true forces (N) of the executed past.
        tilt0: (n,) object tilts now (rad): only added tilt is penalised.
        want_held: if not None, the held-object index the chunk must end with.
    """
    with env.lookahead():
        pred = env.simulate_ahead(cand.actions)
    cand.pred = pred
    fn = np.array([p["f_net"] for p in pred])
    fp = np.array([p["f_peak"] for p in pred])
    cand.f_net, cand.f_peak = fn, fp
    k = len(fn)
    wn = np.r_[hist_net, fn]
    wp = np.r_[hist_peak, fp]
    avg_n = np.array([wn[j + 1:j + 1 + WINDOW].mean() for j in range(k)]) + limits.net_margin
    avg_p = np.array([wp[j + 1:j + 1 + WINDOW].mean() for j in range(k)]) + limits.peak_margin
    now_n = fn + limits.net_margin
    now_p = fp + limits.peak_margin
    rn, rp = avg_n / F_NET, avg_p / F_PEAK
    violation = max(0.0, rn.max() - limits.avg, rp.max() - limits.avg,
                    (now_n / F_NET).max() - limits.now, (now_p / F_PEAK).max() - limits.now)
    tilt = pred[-1]["object_tilt"]
    dtilt = float(np.max(np.maximum(tilt - np.maximum(tilt0, 0.05), 0.0)))
    violation += max(0.0, dtilt - limits.max_tilt)
    last = pred[-1]["tcp_pose"]
    pose1 = np.array([last[0], last[1], _yaw(last)])
    cand.held = int(pred[-1]["held"])
    if want_held is not None and cand.held != want_held:
        violation += 1.0
    cand.progress = (path.to_go(pose0, lateral_weight) - path.to_go(pose1, lateral_weight))
    cand.shove = 0.0
    if obj0 is not None and shove_weight > 0:
        cand.shove = forward_shove(obj0, pred[-1]["object_xyz"], pose1)
        cand.progress -= shove_weight * cand.shove
    soft = (np.maximum(rn - limits.soft, 0.0).mean() + np.maximum(rp - limits.soft, 0.0).mean())
    cand.violation = float(violation)
    cand.feasible = violation <= 0.0
    cand.score = float(cand.progress - 0.03 * soft - 0.05 * dtilt)
    return cand


def forward_shove(obj0: np.ndarray, obj1: np.ndarray, pose1: np.ndarray) -> float:
    """How far obstacles ahead of the tip were shoved forward along the tool axis, m
    (summed): the bulldozing that jams objects against the packed rows behind them.

    Args:
        obj0, obj1: (n, 3) object positions before / after (index 0, the target, ignored).
        pose1: TCP (x, y, yaw) after.
    """
    u = np.array([math.cos(pose1[2]), math.sin(pose1[2])])
    n = np.array([-u[1], u[0]])
    rel = obj1[1:, :2] - pose1[:2]
    ahead = (rel @ u > -0.01) & (np.abs(rel @ n) < 0.05)
    fwd = (obj1[1:, :2] - obj0[1:, :2]) @ u
    return float(np.sum(np.maximum(fwd, 0.0) * ahead))


def _yaw(pose7) -> float:
    """Yaw of a (7,) xyz + quat xyzw pose (level roll and pitch)."""
    qz, qw = float(pose7[5]), float(pose7[6])
    return 2.0 * math.atan2(qz, qw)
