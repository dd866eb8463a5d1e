"""The scripted expert's phases (:mod:`forcediff.sim.expert`), one small class each.

Every 0.8 s chunk :meth:`ScriptedExpert.act <forcediff.sim.expert.ScriptedExpert.act>` hands
the current phase a :class:`Tick` (the observation and privileged state of this chunk). The
phase either returns the chunk's actions or changes the expert's phase and returns None; the
new phase then gets the same tick, so one chunk may pass through several phases (e.g. a
target that seals while pushing: push -> retract). The phase names are the strings the
expert logs in ``events``::

    plan -> push -> retract -> home [-> settle] -> release  (the target)
    push -> extract -> drop -> release_obstacle -> reenter  (an obstacle pulled out)
    push -> let_go -> push                                   (an obstacle let go in place)
    push | retract | home | extract | drop -> reenter -> push
    push | reenter -> give_up                                (a hopeless episode)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from forcediff.sim.expert_geometry import ENTRY_X, Path
from forcediff.sim.expert_motion import hold, search, try_grab
from forcediff.task import HOME_POSE, at_home, home_distance

RETRACT_X: float = -0.09
"""The retraction ends with the tip here (m), the held target clear of the opening."""
DROP_SLOTS: tuple[tuple[float, float], ...] = ((-0.19, 0.105), (-0.19, -0.105),
                                               (-0.19, 0.19), (-0.19, -0.19))
"""Tip (x, y) where pulled-out obstacles are put down, outside the shelf, clear of the entry
lines and of the target's drop at home (each object lies at x <= -0.11 m, |y| >= 0.065 m;
the outer two beside the inner two), m."""
GRAB_MIN_X: float = 0.06
"""Only obstacles met deeper than this (tip x, m) are pulled out; nearer ones are pushed."""


@dataclass
class Tick:
    """What one chunk's decision sees: the env it plans with, the privileged state, the
    measured TCP pose (7,) and its planar pose (x, y, yaw), and the held obstacle (index >= 1
    or -1)."""

    env: Any
    priv: Any
    tcp: np.ndarray
    pose: np.ndarray
    held_obs: int


class Phase:
    """One phase: :meth:`step` returns the chunk (k, 8) or None after changing phase."""

    name = ""

    def step(self, ex, tick: Tick) -> np.ndarray | None:
        raise NotImplementedError

    @staticmethod
    def gives_up(ex, tick: Tick) -> bool:
        """Past ``give_up_s`` with the target neither held nor within 3 cm: give up."""
        if (ex.give_up_s is not None and ex.t >= ex.give_up_s
                and not ex._near_grasp(tick.pose, 0.03)):
            ex._give_up(tick.pose)
            return True
        return False


class Plan(Phase):
    """Choose the first insertion line, then push."""

    name = "plan"

    def step(self, ex, tick):
        ex._plan(tick.priv)


class Push(Phase):
    """Push along the line toward the target's grasp pose (snaking through the clutter); a
    stall in front of an obstacle tries to seal it; the suction is on near the grasp."""

    name = "push"

    def step(self, ex, tick):
        pose, priv = tick.pose, tick.priv
        if priv["target_held"]:
            ex._set_phase("retract")
            ex._retract_path(pose)
            ex.best_to_go = math.inf
            ex.stall = 0
            return None
        if tick.held_obs > 0:
            if ex.extraction_forbidden():
                ex._set_phase("let_go")
                ex.release_chunks = 0
            else:
                ex._begin_extract(pose, tick.held_obs)
            return None
        if self.gives_up(ex, tick):
            return None
        ex._follow_target(priv)
        if ex.stall >= ex.grab_after and pose[0] > GRAB_MIN_X:
            grab = try_grab(ex, tick.env, pose, priv)
            if grab is not None:
                ex._track_progress(pose, grab.label, reenter=False)
                return grab.actions
        cand = search(ex, tick.env, pose, priv, ex._near_grasp(pose), None)
        ex._track_progress(pose, cand.label)
        return cand.actions


class Reenter(Phase):
    """Back out to the opening and slide to the next line's entry, then push again."""

    name = "reenter"

    def step(self, ex, tick):
        if self.gives_up(ex, tick):
            return None
        cand = search(ex, tick.env, tick.pose, tick.priv, False, None)
        ex._track_reenter(tick.pose, cand)
        return cand.actions


class Extract(Phase):
    """An obstacle sealed on the cup: pull it straight back out of the shelf."""

    name = "extract"

    def step(self, ex, tick):
        pose = tick.pose
        if tick.held_obs != ex.extract_k:   # lost it: let go, in again on the best line
            ex._begin_reentry(pose, fresh=True)
            return None
        if tick.tcp[0] < RETRACT_X + 0.01:
            ex._set_phase("drop")
            k = (ex.n_extract - 1) % len(DROP_SLOTS)
            slot = DROP_SLOTS[k]
            # inner slots: straight back, then sideways; outer slots: sideways in front of
            # the inner ones, then straight back beside them
            via = (slot[0], pose[1]) if k < 2 else (pose[0], slot[1])
            ex.path = Path([(pose[0], pose[1], pose[2]), (via[0], via[1], 0.0),
                            (slot[0], slot[1], 0.0)])
            return None
        cand = search(ex, tick.env, pose, tick.priv, True, ex.extract_k)
        ex._track_retract(pose, cand)
        return cand.actions


class Drop(Phase):
    """Carry the pulled-out obstacle to its drop slot outside the shelf."""

    name = "drop"

    def step(self, ex, tick):
        if tick.held_obs != ex.extract_k:
            ex._begin_reentry(tick.pose, fresh=True)
            return None
        if ex.path.to_go(tick.pose) < 0.015:
            ex._set_phase("release_obstacle")
            ex.release_chunks = 0
            return None
        return search(ex, tick.env, tick.pose, tick.priv, True, ex.extract_k).actions


def suction_off_until_let_go(ex, tick: Tick) -> np.ndarray | None:
    """One chunk of letting an obstacle go: suction off with the TCP held (the chunk), or
    None once at least one such chunk has passed and the cup holds no obstacle. The phase
    that starts letting go sets ``ex.release_chunks = 0``."""
    if ex.release_chunks >= 1 and tick.held_obs < 0:
        return None
    ex.release_chunks += 1
    return hold(ex, tick.pose, suction=False)


class ReleaseObstacle(Phase):
    """Suction off and hold until the obstacle has let go, then in again on the best line."""

    name = "release_obstacle"

    def step(self, ex, tick):
        chunk = suction_off_until_let_go(ex, tick)
        if chunk is None:
            # slide out sideways behind the put-down object, then to the next entry
            ex._begin_reentry(tick.pose, fresh=True, via=(tick.pose[0] - 0.005, 0.0))
        return chunk


class LetGo(Phase):
    """An obstacle sealed on the cup while none may be pulled out (``release_sealed``):
    suction off where it is and hold until it has let go, then push on."""

    name = "let_go"

    def step(self, ex, tick):
        chunk = suction_off_until_let_go(ex, tick)
        if chunk is None:
            ex._set_phase("push")
        return chunk


class Retract(Phase):
    """The target sealed: pull it back along the line out of the shelf."""

    name = "retract"

    def step(self, ex, tick):
        pose = tick.pose
        if tick.tcp[0] < RETRACT_X + 0.01:
            ex._set_phase("home")
            ex.path = Path([(pose[0], pose[1], pose[2]), (HOME_POSE[0], HOME_POSE[1], 0.0)])
            return None
        if not tick.priv["target_held"]:   # lost the target: back out and go in again
            ex._begin_reentry(pose)
            return None
        cand = search(ex, tick.env, pose, tick.priv, True, 0)
        ex._track_retract(pose, cand)
        return cand.actions


class Home(Phase):
    """Carry the held target to HOME_POSE above the goal region. Carried past home (further
    out than HOME_POSE's x, e.g. by an overshoot), it heads straight back to HOME_POSE from
    where the TCP is, at the carrying speed. Within the home tolerance but further than
    ``home_settle_m`` from HOME_POSE it commands HOME_POSE itself until it is that close."""

    name = "home"

    def step(self, ex, tick):
        if at_home(tick.tcp) and tick.priv["target_held"]:
            if home_distance(tick.tcp) > ex.home_settle_m:
                return ex._hold_home(suction=True)   # inside the tolerance: close in on home
            ex._set_phase("settle" if ex.home_dwell_chunks > 0 else "release")
            ex.settle_chunks = 0
            return None
        if not tick.priv["target_held"]:
            ex._begin_reentry(tick.pose)
            return None
        if tick.tcp[0] < HOME_POSE[0]:
            p = tick.pose
            ex.path = Path([(p[0], p[1], p[2]), (HOME_POSE[0], HOME_POSE[1], 0.0)])
        return search(ex, tick.env, tick.pose, tick.priv, True, 0).actions


class Settle(Phase):
    """At home with the target held: hold it still at HOME_POSE for ``home_dwell_s`` (whole
    chunks; rising by ``home_lift_m`` over them), then release."""

    name = "settle"

    def step(self, ex, tick):
        if not tick.priv["target_held"]:
            ex._begin_reentry(tick.pose)
            return None
        if ex.settle_chunks >= ex.home_dwell_chunks:
            ex._set_phase("release")
            return None
        ex.settle_chunks += 1
        return ex._hold_home(suction=True, lift=ex.dwell_lift(ex.settle_chunks - 1))


class Release(Phase):
    """At home (raised by ``home_lift_m``): suction off, hold still (the target drops into the
    goal region)."""

    name = "release"

    def step(self, ex, tick):
        return ex._hold_home(suction=False, lift=ex.home_lift_m)


class GiveUp(Phase):
    """Back out of the shelf along the current heading, then idle until the timeout."""

    name = "give_up"

    def step(self, ex, tick):
        if tick.tcp[0] < ENTRY_X:
            return hold(ex, tick.pose, suction=False)  # out of the shelf: idle, no lookahead
        return search(ex, tick.env, tick.pose, tick.priv, False, None).actions


PHASES: dict[str, Phase] = {p.name: p for p in (Plan(), Push(), Reenter(), Extract(), Drop(),
                                                 ReleaseObstacle(), LetGo(), Retract(), Home(),
                                                 Settle(), Release(), GiveUp())}
"""Every phase by the name the expert logs."""
