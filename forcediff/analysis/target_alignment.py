"""Target alignment of evaluation episodes: did the policy reach the target's lane?

The target sits at the back of the shelf in one of a few lanes (its y). A policy that drives in
at the wrong y passes beside it and ends at the back wall or in a timeout, whatever its force
inputs. For every recorded episode this finds the first observation at which the TCP is within
``depth_margin`` (m) of the target's depth (its x) and reports the TCP's lateral offset from
the target there (m, TCP y minus target y) and the smallest offset afterwards. The target's
pose comes from the scene itself: the environment is reset with the episode's seed (no physics
step, no camera).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Iterable, Mapping

import numpy as np

DEPTH_MARGIN: float = 0.06
"""An episode counts as at the target's depth once the TCP x is within this of the target's x, m."""
LANE_TOLERANCE: float = 0.03
"""A lateral offset below this (m) counts as the target's lane (the lanes are ~7.5 cm apart)."""


@dataclass
class Alignment:
    """One episode's alignment (lengths in m; ``None`` where the TCP never got that deep)."""

    index: int
    outcome: str
    target_y: float
    reached_depth: bool
    lateral_at_depth: float | None
    min_lateral_after: float | None
    step_at_depth: int | None


def episode_alignment(tcp_pos: np.ndarray, target_xy, index: int = -1, outcome: str = "",
                      depth_margin: float = DEPTH_MARGIN) -> Alignment:
    """Alignment of one TCP trace ``tcp_pos`` (T + 1, 3) m against the target at ``target_xy``."""
    tcp = np.asarray(tcp_pos, dtype=np.float64)
    tx, ty = float(target_xy[0]), float(target_xy[1])
    deep = np.flatnonzero(tcp[:, 0] > tx - depth_margin)
    if len(deep) == 0:
        return Alignment(index, outcome, ty, False, None, None, None)
    k = int(deep[0])
    lat = tcp[deep, 1] - ty
    return Alignment(index, outcome, ty, True, float(lat[0]), float(np.abs(lat).min()), k)


def target_positions(env, seeds: Iterable[int]) -> list[np.ndarray]:
    """The target's (x, y) in each scene ``seed``, m, from ``env.reset(seed)``'s privileged info."""
    return [np.asarray(env.reset(seed=int(s))[1]["privileged"]["target_pose"][:2], dtype=np.float64)
            for s in seeds]


def alignment_table(records, env) -> list[Alignment]:
    """The :class:`Alignment` of every :class:`~forcediff.analysis.records.EpisodeRecord`, its
    scene rebuilt in ``env`` (the env the episodes ran in: same obstacle count)."""
    targets = target_positions(env, [r.seed for r in records])
    return [episode_alignment(r.tcp_pos, t, r.index, r.outcome) for r, t in zip(records, targets)]


def alignment_summary(rows: list[Alignment], lane_tolerance: float = LANE_TOLERANCE) -> dict[str, Any]:
    """Counts and the median |lateral offset| at the target's depth (m) over the episodes
    that got there; ``in_lane`` counts those within ``lane_tolerance``."""
    at = [abs(r.lateral_at_depth) for r in rows if r.reached_depth]
    return {"n": len(rows), "reached_depth": len(at),
            "in_lane": int(sum(a < lane_tolerance for a in at)),
            "median_abs_lateral_at_depth_m": float(np.median(at)) if at else None}


def alignment_markdown(rows: list[Alignment], summary: Mapping[str, Any]) -> str:
    """A per-episode table (mm) and the summary line."""
    lines = ["| scene | outcome | target y (mm) | offset at depth (mm) | smallest offset after (mm) |",
             "|---|---|---|---|---|"]
    for r in rows:
        at = "–" if r.lateral_at_depth is None else f"{1000 * r.lateral_at_depth:+.0f}"
        after = "–" if r.min_lateral_after is None else f"{1000 * r.min_lateral_after:.0f}"
        lines.append(f"| {r.index} | {r.outcome} | {1000 * r.target_y:+.0f} | {at} | {after} |")
    med = summary["median_abs_lateral_at_depth_m"]
    lines.append("")
    lines.append(f"{summary['reached_depth']} of {summary['n']} episodes reached the target's depth, "
                 f"{summary['in_lane']} of them within {1000 * LANE_TOLERANCE:.0f} mm of its lane; median "
                 f"|offset| at depth {'–' if med is None else f'{1000 * med:.0f} mm'}.")
    return "\n".join(lines)


def rows_as_dicts(rows: list[Alignment]) -> list[dict]:
    """The rows as plain dicts (JSON)."""
    return [asdict(r) for r in rows]
