"""The simulator's success bookkeeping after a release: when the suction lets the held target
go, the env watches it for the settling time of the task's success test
(:func:`forcediff.task.success_test`: released at home, the target at rest inside the goal
region, nothing held)."""

from __future__ import annotations

import numpy as np

from forcediff.schema import CONTROL_DT
from forcediff.task import SETTLE_TIME, success_test


class ReleaseWatch:
    """The last release of an episode and whether it has succeeded.

    ``success_time`` is the command time (s) of the release that succeeded, or None.
    """

    def __init__(self):
        self.success_time: float | None = None
        self._release: dict | None = None

    def released(self, time_s: float, at_home: bool) -> None:
        """The suction was switched off at command time ``time_s`` (s) holding the target,
        with the TCP at home (``at_home``) or not: watch it from now."""
        self._release = {"time": time_s, "at_home": at_home, "steps": 0}

    def check(self, target_speed: float, target_xy: np.ndarray, nothing_held: bool) -> bool:
        """After one more control step: whether the episode has succeeded (once it has, it
        stays so). ``target_speed``: the target's linear speed, m/s; ``target_xy``: its (x, y),
        m. A release that has not succeeded within the task's SETTLE_TIME is forgotten."""
        if self.success_time is not None:
            return True
        rel = self._release
        if rel is None:
            return False
        rel["steps"] += 1
        if success_test(rel["at_home"], target_xy, target_speed, nothing_held):
            self.success_time = rel["time"]
            return True
        if rel["steps"] * CONTROL_DT > SETTLE_TIME:
            self._release = None
        return False
