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

A phase reaches the expert only through :class:`PhaseExpert`, the expert's public interface for
its phases (what they read, set and call); the chunk search they move with
(:mod:`~forcediff.sim.expert_motion`) reads the expert's search state itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from forcediff.sim.expert_geometry import ENTRY_X, Path
from forcediff.sim.expert_motion import hold, search, try_grab
from forcediff.sim.expert_search import Candidate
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


@runtime_checkable
class PhaseExpert(Protocol):
    """What a phase may use of the expert (:class:`~forcediff.sim.expert.ScriptedExpert`
    implements it). Poses are planar TCP poses ``(x, y, yaw)`` (3,) in m / rad; ``priv`` is
    the env's privileged observation."""

    t: float
    """Sim time of the current chunk, s."""
    path: Path
    """The path the chunk search follows now."""
    best_to_go: float
    """Least distance to go along ``path`` so far (m; progress is 1 cm less)."""
    stall: int
    """Chunks without progress (a relaxing chunk counts double)."""
    grab_after: int
    """Stalled chunks before a suction try on the obstacle in front."""
    give_up_s: float | None
    """Sim time (s) after which a hopeless episode is abandoned (None: never)."""
    n_extract: int
    """Obstacles pulled out this episode."""
    extract_k: int
    """Index of the obstacle being pulled out (-1: none)."""
    release_chunks: int
    """Chunks spent letting an obstacle go (the phase that starts letting go sets 0)."""
    settle_chunks: int
    """Chunks of the dwell at home done."""
    home_dwell_chunks: int
    """Chunks of the dwell at home (0: release at once)."""
    home_lift_m: float
    """Lift over the dwell, m (the release happens at that height)."""
    home_settle_m: float
    """The carry to home goes on until the TCP is this close to HOME_POSE, m."""

    def set_phase(self, phase: str) -> None:
        """Make ``phase`` (a key of :data:`PHASES`) current and log it in ``events``."""

    def plan(self, priv: Mapping[str, Any]) -> None:
        """Choose the first insertion line and begin pushing."""

    def follow_target(self, priv: Mapping[str, Any]) -> None:
        """Re-aim the current line at the target where pushing has displaced it."""

    def set_retract_path(self, pose: np.ndarray) -> None:
        """Path straight back along the grasp axis until the held object clears the shelf."""

    def track_progress(self, pose: np.ndarray, label: str, reenter: bool = True) -> None:
        """Count a pushing chunk as progress or stall (``reenter``: stalled, begin re-entry)."""

    def track_reenter(self, pose: np.ndarray, cand: Candidate) -> None:
        """Count a chunk of the way to the next line's entry; there, push along that line."""

    def track_retract(self, pose: np.ndarray, cand: Candidate) -> None:
        """Count a chunk of pulling back; stalled, let go and come in again on another line."""

    def begin_reentry(self, pose: np.ndarray, fresh: bool = False, via=None) -> None:
        """Back out to the opening (or through ``via``, (x, y) m) to the next line's entry."""

    def begin_extract(self, pose: np.ndarray, k: int) -> None:
        """Obstacle ``k`` is sealed on the cup: pull it straight back out of the shelf."""

    def extraction_forbidden(self) -> bool:
        """Whether a sealed obstacle is to be let go where it is rather than pulled out."""

    def near_grasp(self, pose: np.ndarray, within: float = 0.05) -> bool:
        """Whether ``pose`` is within ``within`` (m) of the grasp along the path."""

    def give_up(self, pose: np.ndarray) -> None:
        """Abandon the episode: back out of the shelf and idle until the timeout."""

    def hold_home(self, suction: bool, lift: np.ndarray | float = 0.0) -> np.ndarray:
        """A chunk (chunk, 8) at HOME_POSE raised by ``lift`` (m; scalar or one per step)."""

    def dwell_lift(self, chunk_i: int) -> np.ndarray:
        """The lift (m) of each step of the dwell's ``chunk_i``-th chunk."""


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

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        raise NotImplementedError

    @staticmethod
    def gives_up(ex: PhaseExpert, tick: Tick) -> bool:
        """Past ``give_up_s`` with the target neither held nor within 3 cm: give up."""
        if (ex.give_up_s is not None and ex.t >= ex.give_up_s
                and not ex.near_grasp(tick.pose, 0.03)):
            ex.give_up(tick.pose)
            return True
        return False


class Plan(Phase):
    """Choose the first insertion line, then push."""

    name = "plan"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        ex.plan(tick.priv)


class Push(Phase):
    """Push along the line toward the target's grasp pose (snaking through the clutter); a
    stall in front of an obstacle tries to seal it; the suction is on near the grasp."""

    name = "push"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        pose, priv = tick.pose, tick.priv
        if priv["target_held"]:
            ex.set_phase("retract")
            ex.set_retract_path(pose)
            ex.best_to_go = math.inf
            ex.stall = 0
            return None
        if tick.held_obs > 0:
            if ex.extraction_forbidden():
                ex.set_phase("let_go")
                ex.release_chunks = 0
            else:
                ex.begin_extract(pose, tick.held_obs)
            return None
        if self.gives_up(ex, tick):
            return None
        ex.follow_target(priv)
        if ex.stall >= ex.grab_after and pose[0] > GRAB_MIN_X:
            grab = try_grab(ex, tick.env, pose, priv)
            if grab is not None:
                ex.track_progress(pose, grab.label, reenter=False)
                return grab.actions
        cand = search(ex, tick.env, pose, priv, ex.near_grasp(pose), None)
        ex.track_progress(pose, cand.label)
        return cand.actions


class Reenter(Phase):
    """Back out to the opening and slide to the next line's entry, then push again."""

    name = "reenter"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        if self.gives_up(ex, tick):
            return None
        cand = search(ex, tick.env, tick.pose, tick.priv, False, None)
        ex.track_reenter(tick.pose, cand)
        return cand.actions


class Extract(Phase):
    """An obstacle sealed on the cup: pull it straight back out of the shelf."""

    name = "extract"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        pose = tick.pose
        if tick.held_obs != ex.extract_k:   # lost it: let go, in again on the best line
            ex.begin_reentry(pose, fresh=True)
            return None
        if tick.tcp[0] < RETRACT_X + 0.01:
            ex.set_phase("drop")
            k = (ex.n_extract - 1) % len(DROP_SLOTS)
            slot = DROP_SLOTS[k]
            # inner slots: straight back, then sideways; outer slots: sideways in front of
            # the inner ones, then straight back beside them
            via = (slot[0], pose[1]) if k < 2 else (pose[0], slot[1])
            ex.path = Path([(pose[0], pose[1], pose[2]), (via[0], via[1], 0.0),
                            (slot[0], slot[1], 0.0)])
            return None
        cand = search(ex, tick.env, pose, tick.priv, True, ex.extract_k)
        ex.track_retract(pose, cand)
        return cand.actions


class Drop(Phase):
    """Carry the pulled-out obstacle to its drop slot outside the shelf."""

    name = "drop"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        if tick.held_obs != ex.extract_k:
            ex.begin_reentry(tick.pose, fresh=True)
            return None
        if ex.path.to_go(tick.pose) < 0.015:
            ex.set_phase("release_obstacle")
            ex.release_chunks = 0
            return None
        return search(ex, tick.env, tick.pose, tick.priv, True, ex.extract_k).actions


def suction_off_until_let_go(ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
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

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        chunk = suction_off_until_let_go(ex, tick)
        if chunk is None:
            # slide out sideways behind the put-down object, then to the next entry
            ex.begin_reentry(tick.pose, fresh=True, via=(tick.pose[0] - 0.005, 0.0))
        return chunk


class LetGo(Phase):
    """An obstacle sealed on the cup while none may be pulled out (``release_sealed``):
    suction off where it is and hold until it has let go, then push on."""

    name = "let_go"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        chunk = suction_off_until_let_go(ex, tick)
        if chunk is None:
            ex.set_phase("push")
        return chunk


class Retract(Phase):
    """The target sealed: pull it back along the line out of the shelf."""

    name = "retract"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        pose = tick.pose
        if tick.tcp[0] < RETRACT_X + 0.01:
            ex.set_phase("home")
            ex.path = Path([(pose[0], pose[1], pose[2]), (HOME_POSE[0], HOME_POSE[1], 0.0)])
            return None
        if not tick.priv["target_held"]:   # lost the target: back out and go in again
            ex.begin_reentry(pose)
            return None
        cand = search(ex, tick.env, pose, tick.priv, True, 0)
        ex.track_retract(pose, cand)
        return cand.actions


class Home(Phase):
    """Carry the held target to HOME_POSE above the goal region. Carried past home (further
    out than HOME_POSE's x, e.g. by an overshoot), it heads straight back to HOME_POSE from
    where the TCP is, at the carrying speed. Within the home tolerance but further than
    ``home_settle_m`` from HOME_POSE it commands HOME_POSE itself until it is that close."""

    name = "home"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        if at_home(tick.tcp) and tick.priv["target_held"]:
            if home_distance(tick.tcp) > ex.home_settle_m:
                return ex.hold_home(suction=True)   # inside the tolerance: close in on home
            ex.set_phase("settle" if ex.home_dwell_chunks > 0 else "release")
            ex.settle_chunks = 0
            return None
        if not tick.priv["target_held"]:
            ex.begin_reentry(tick.pose)
            return None
        if tick.tcp[0] < HOME_POSE[0]:
            p = tick.pose
            ex.path = Path([(p[0], p[1], p[2]), (HOME_POSE[0], HOME_POSE[1], 0.0)])
        return search(ex, tick.env, tick.pose, tick.priv, True, 0).actions


class Settle(Phase):
    """At home with the target held: hold it still at HOME_POSE for ``home_dwell_s`` (whole
    chunks; rising by ``home_lift_m`` over them), then release."""

    name = "settle"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        if not tick.priv["target_held"]:
            ex.begin_reentry(tick.pose)
            return None
        if ex.settle_chunks >= ex.home_dwell_chunks:
            ex.set_phase("release")
            return None
        ex.settle_chunks += 1
        return ex.hold_home(suction=True, lift=ex.dwell_lift(ex.settle_chunks - 1))


class Release(Phase):
    """At home (raised by ``home_lift_m``): suction off, hold still (the target drops into the
    goal region)."""

    name = "release"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        return ex.hold_home(suction=False, lift=ex.home_lift_m)


class GiveUp(Phase):
    """Back out of the shelf along the current heading, then idle until the timeout."""

    name = "give_up"

    def step(self, ex: PhaseExpert, tick: Tick) -> np.ndarray | None:
        if tick.tcp[0] < ENTRY_X:
            return hold(ex, tick.pose, suction=False)  # out of the shelf: idle, no lookahead
        return search(ex, tick.env, tick.pose, tick.priv, False, None).actions


PHASES: dict[str, Phase] = {p.name: p for p in (Plan(), Push(), Reenter(), Extract(), Drop(),
                                                 ReleaseObstacle(), LetGo(), Retract(), Home(),
                                                 Settle(), Release(), GiveUp())}
"""Every phase by the name the expert logs."""
