"""Failed reactions and the end-effector motion that follows a force: THE one definition.

The failed reaction: at step t the *instantaneous measured* force exceeds F_net
(net wrench force) or F_peak (peak taxel force) and the TCP position moves less than 0.5 cm
between t and t + 8 (one reaction window, δt_react = n_act / f_s = 0.8 s); the last 8 steps
of an episode are not judged (their future is unknown). The paper counts 412 (baseline),
17 (wrench), 72 (tactile) and 22 (wrench_tactile) over 40 evaluations each.

"Moves" is the straight-line displacement ‖p(t + 8) − p(t)‖ of the TCP position, the same
quantity the force–motion heatmaps plot (:func:`displacement_next`). Every caller — the
evaluation summary, the heatmaps, the expert's figures — uses these functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forcediff.safety import F_NET, F_PEAK
from forcediff.schema import N_ACTION_STEPS

REACTION_STEPS: int = N_ACTION_STEPS
"""Steps between a force and the motion it is judged by (0.8 s at 10 Hz)."""
MIN_REACTION_DISPLACEMENT: float = 0.005
"""A reaction moves the TCP at least this far within REACTION_STEPS, m (0.5 cm)."""


def _as_1d(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"'{name}' must be a (T,) per-step trace, got shape {a.shape}")
    return a


def _as_positions(tcp_pos) -> np.ndarray:
    p = np.asarray(tcp_pos, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (3, 7):
        raise ValueError(f"'tcp_pos' must be (T, 3) positions (or (T, 7) poses), got shape {p.shape}")
    return p[:, 0:3]


def displacement_next(tcp_pos, steps: int = REACTION_STEPS) -> np.ndarray:
    """TCP displacement over the next ``steps`` steps, ‖p(t + steps) − p(t)‖.

    Args:
        tcp_pos: (T, 3) TCP positions in m (a (T, 7) pose trace is accepted; xyz is used).
        steps: look-ahead in control steps (default 8 = 0.8 s).

    Returns:
        (T,) float64 displacement in m; NaN for the last ``steps`` steps (not judged).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    p = _as_positions(tcp_pos)
    out = np.full(len(p), np.nan)
    if len(p) > steps:
        out[:-steps] = np.linalg.norm(p[steps:] - p[:-steps], axis=1)
    return out


@dataclass(frozen=True)
class ReactionReport:
    """Failed reactions of one episode.

    ``mask`` is (T,) bool: step t is a failed reaction. ``net`` / ``peak`` count the failed
    steps whose net / peak force was over its threshold (a step over both counts in both);
    ``count`` counts each failed step once. ``judged`` is the number of steps judged.
    """

    mask: np.ndarray
    count: int
    net: int
    peak: int
    judged: int


def failed_reactions(f_net, f_peak, tcp_pos, f_net_threshold: float = F_NET,
                     f_peak_threshold: float = F_PEAK, steps: int = REACTION_STEPS,
                     min_displacement: float = MIN_REACTION_DISPLACEMENT) -> ReactionReport:
    """Find the failed reactions of one episode (the module docstring).

    Args:
        f_net: (T,) instantaneous measured net force ‖wrench[0:3]‖ per step, N.
        f_peak: (T,) instantaneous measured peak taxel force per step, N.
        tcp_pos: (T, 3) TCP positions, m.
        f_net_threshold, f_peak_threshold: force thresholds (strictly exceeded), N.
        steps: reaction window in steps (the last ``steps`` steps are not judged).
        min_displacement: displacement a reaction must reach (strictly less fails), m.

    Returns:
        :class:`ReactionReport`.
    """
    fn, fp = _as_1d("f_net", f_net), _as_1d("f_peak", f_peak)
    p = _as_positions(tcp_pos)
    if not len(fn) == len(fp) == len(p):
        raise ValueError(f"trace lengths differ: f_net {len(fn)}, f_peak {len(fp)}, tcp_pos {len(p)}")
    disp = displacement_next(p, steps)
    judged = np.isfinite(disp)
    still = judged & (np.where(judged, disp, np.inf) < min_displacement)
    over_net = fn > f_net_threshold
    over_peak = fp > f_peak_threshold
    mask = still & (over_net | over_peak)
    return ReactionReport(mask=mask, count=int(mask.sum()), net=int((mask & over_net).sum()),
                          peak=int((mask & over_peak).sum()), judged=int(judged.sum()))


def count_failed_reactions(f_net, f_peak, tcp_pos, **kwargs) -> int:
    """Number of failed reactions of one episode; see :func:`failed_reactions`."""
    return failed_reactions(f_net, f_peak, tcp_pos, **kwargs).count


def total_failed_reactions(episodes, **kwargs) -> int:
    """Sum of failed reactions over episodes, each a mapping (or record) with ``f_net``,
    ``f_peak`` and ``tcp_pos`` traces."""
    total = 0
    for ep in episodes:
        get = ep.__getitem__ if isinstance(ep, dict) else (lambda k, e=ep: getattr(e, k))
        total += count_failed_reactions(get("f_net"), get("f_peak"), get("tcp_pos"), **kwargs)
    return total
