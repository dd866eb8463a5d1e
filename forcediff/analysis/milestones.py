"""How far evaluation episodes got on the way to a retrieval, from their recorded traces.

A failed episode may still have done most of the task. The milestones, in task order:

* ``sealed``: the grasp signal came on (the cup sealed on some object, target or obstacle);
* ``held_target``: the cup held the target (simulator records only: privileged state);
* ``target_out``: the target held with the TCP outside the shelf (x < :data:`SHELF_FRONT_X`);
* ``target_home``: the target held with the TCP at home (its position within
  :data:`~forcediff.task.HOME_POS_TOL` of HOME_POSE's; the records keep no orientation);
* ``success``: released at home and at rest in the goal region (the episode's outcome).

Records written before the grasp traces existed have none: their milestones are ``None``.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

SHELF_FRONT_X: float = 0.0
"""x of the shelf's opening in the cabinet frame, m (the shelf lies at x > 0)."""
MILESTONES: tuple[str, ...] = ("sealed", "held_target", "target_out", "target_home", "success")
"""The milestones in task order."""


def episode_milestones(rec) -> dict[str, bool | None]:
    """The milestones one :class:`~forcediff.analysis.records.EpisodeRecord` reached (None:
    its traces do not tell)."""
    from forcediff.task import HOME_POS_TOL, HOME_POSE

    grasp, held = rec.grasp, rec.target_held
    home = np.linalg.norm(np.asarray(rec.tcp_pos, dtype=np.float64) - HOME_POSE[0:3], axis=1) <= HOME_POS_TOL
    out: dict[str, bool | None] = {
        "sealed": None if grasp is None else bool(np.any(grasp)),
        "held_target": None if held is None else bool(np.any(held)),
        "target_out": None if held is None else bool(np.any(held & (rec.tcp_pos[:, 0] < SHELF_FRONT_X))),
        "target_home": None if held is None else bool(np.any(held & home)),
        "success": rec.outcome == "success",
    }
    return out


def milestone_counts(records: Iterable) -> dict[str, int | None]:
    """``{"n": episodes, milestone: episodes that reached it}``; a milestone is None when some
    record does not tell."""
    rows = [episode_milestones(r) for r in records]
    counts: dict[str, int | None] = {"n": len(rows)}
    for m in MILESTONES:
        vals = [r[m] for r in rows]
        counts[m] = None if any(v is None for v in vals) else int(sum(vals))
    return counts


def milestone_markdown(by_name: dict[str, dict[str, int | None]]) -> str:
    """A table, one row per evaluation ``{name: milestone_counts(...)}``."""
    lines = ["| evaluation | n | sealed | held the target | target out of the shelf | target at home "
             "| success |", "|---|---|---|---|---|---|---|"]
    for name, c in by_name.items():
        cells = ["–" if c[m] is None else str(c[m]) for m in MILESTONES]
        lines.append(f"| {name} | {c['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
