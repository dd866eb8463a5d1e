"""The scripted expert's chunk search: which 0.8 s motion to execute next, chosen by lookahead.

Every phase of the expert (:mod:`~forcediff.sim.expert_phases`) that moves in contact asks
:func:`search` for its next chunk: a handful of candidate end poses along the expert's current
path (:func:`candidates`: advance at a speed ladder, diagonals, sweeps, yaw, back-offs, relax)
is simulated ahead on a copy of the state (:func:`~forcediff.sim.expert_search.evaluate`), and
the first candidate that makes its required progress within the force budget, or else the best
feasible one, is committed (:func:`commit`). :func:`try_grab` searches short suction-on motions
onto a blocking obstacle's face the same way; :func:`hold` keeps the TCP where it is.

The functions read and update the search state the expert keeps (``cmd``, ``hist_net``,
``hist_peak``, ``free_chunks``, ``last_label``, ``n_evals``, ``trace``) and read its phase,
path and settings; ``ex`` is the :class:`~forcediff.sim.expert.ScriptedExpert`.
"""

from __future__ import annotations

import math

import numpy as np

from forcediff.schema import make_action
from forcediff.sim.expert_geometry import grasp_pose, wrap
from forcediff.sim.expert_search import WINDOW, Candidate, chunk_actions, evaluate
from forcediff.task import HOME_POSE

Z_TRAVEL: float = float(HOME_POSE[2])
"""TCP height during the whole episode, m (the plate's mid-height on the objects)."""
MAX_CHUNK_MOVE: float = 0.06
"""Largest commanded move per 0.8 s chunk out of contact, m (7.5 cm/s); 3 cm in the shelf."""
RETRACT_STEP: float = 0.04
"""First-choice pull per 0.8 s chunk with the target held (5 cm/s), m; slower candidates
follow when the seal or the force budget would not hold."""
RETRACT_LADDER: tuple[float, ...] = (RETRACT_STEP, 0.03, 0.022, 0.016)
"""Pulls per chunk (m) tried in turn with an object held (5, 3.75, 2.75, 2 cm/s): the first
the lookahead predicts keeps the seal within the force budget (and makes at least half its
nominal progress) is executed; the slower and sideways candidates are compared only when none
does."""
FREE_FORCE: float = 4.0
"""Net force (N) below which a chunk counts as free of contact for the fast advance."""
GRAB_REACH: float = 0.03
"""An obstacle counts as in front of the cup when its face is within this distance, m."""
GRAB_MAX_MOVE: float = 0.04
"""Longest move (m) of a grab chunk onto an obstacle's face."""
MAX_LEAD: float = 0.004
"""Largest distance (m) a new chunk starts from the measured TCP (caps the stored spring
force of the compliant drive at ~12 N)."""


def blockers_ahead(pose, priv) -> list[int]:
    """Objects in front of the cup (touching or nearly): the target first, then the
    obstacles, nearest first."""
    from forcediff.sim.objects import OBJECT_KINDS

    xyz = np.asarray(priv["xyz"], dtype=np.float64)
    u = np.array([math.cos(pose[2]), math.sin(pose[2])])
    n = np.array([-u[1], u[0]])
    out = []
    for j in range(len(xyz)):
        r = OBJECT_KINDS[priv["kinds"][j]].radius
        rel = xyz[j, :2] - pose[:2]
        along, lat = float(rel @ u), abs(float(rel @ n))
        if 0.0 < along < r + GRAB_REACH and lat < r + 0.01 and xyz[j, 0] > 0.0 \
                and priv["tilt"][j] < 0.2:
            out.append((along if j else -1.0, j))
    return [j for _, j in sorted(out)][:2]


def try_grab(ex, env, pose, priv) -> Candidate | None:
    """Stalled in front of an obstacle: find (by lookahead) a short suction-on motion
    onto one of its faces that seals it, to pull it out of the shelf (the paper:
    "multiple suction attempts to move impeding obstacles aside")."""
    start = chunk_start(ex, pose)
    tilt0 = np.asarray(priv["tilt"], dtype=np.float64)
    xyz = np.asarray(priv["xyz"], dtype=np.float64)
    cands = []
    for j in blockers_ahead(pose, priv):
        if j and ex.n_extract >= ex.max_extract:
            continue
        rel = xyz[j, :2] - pose[:2]
        toward = math.atan2(rel[1], rel[0])
        yaws = [pose[2]] if abs(wrap(toward - pose[2])) < 0.02 else [toward, pose[2]]
        for ay in yaws:
            ay = pose[2] + float(np.clip(wrap(ay - pose[2]), -0.35, 0.35))
            g = grasp_pose(priv["kinds"][j], xyz[j], float(priv["yaw"][j]), ay)
            if abs(wrap(g.yaw - pose[2])) > 0.35:
                continue
            for deeper in (0.003, 0.008):
                end = np.array([g.x + deeper * g.axis[0], g.y + deeper * g.axis[1], g.yaw])
                if float(np.linalg.norm(end[:2] - start[:2])) > GRAB_MAX_MOVE:
                    continue
                cands.append((j, deeper, end))
    for j, deeper, end in cands:
        c = Candidate(f"grab{j}", end)
        c.end[2] = start[2] + float(np.clip(wrap(end[2] - start[2]), -0.2, 0.2))
        c.actions = chunk_actions(start, c.end, Z_TRAVEL, True)
        evaluate(env, c, ex.path, pose, ex.hist_net, ex.hist_peak, tilt0,
                 ex.limits, j, 1.5)
        ex.n_evals += 1
        if ex.verbose:
            print(f"[expert] t={ex.t:5.1f} grab obj{j} deeper={deeper} held={c.held} "
                  f"viol={c.violation:.3f} fmax={c.f_net.max():.1f}/{c.f_peak.max():.1f}")
        if c.feasible:
            commit(ex, c)
            ex.trace.append((round(ex.t, 1), ex.phase, c.label, 0.0,
                             round(ex.path.to_go(pose), 3),
                             round(float(c.f_net.max()), 1),
                             round(float(c.f_peak.max()), 1), c.held))
            return c
    return None


def hold(ex, pose, suction: bool) -> np.ndarray:
    c = chunk_start(ex, pose)
    ex.cmd = c.copy()
    a = make_action([c[0], c[1], Z_TRAVEL], c[2], suction)
    ex.hist_net = np.r_[ex.hist_net, np.zeros(WINDOW)][-WINDOW:]
    ex.hist_peak = np.r_[ex.hist_peak, np.zeros(WINDOW)][-WINDOW:]
    return np.repeat(a[None], ex.chunk, axis=0)


def chunk_start(ex, pose) -> np.ndarray:
    """Start of the next chunk: the last command, pulled to within MAX_LEAD of the TCP."""
    c = ex.cmd.copy()
    d = c[:2] - pose[:2]
    n = float(np.linalg.norm(d))
    if n > MAX_LEAD:
        c[:2] = pose[:2] + d * (MAX_LEAD / n)
    dy = wrap(c[2] - pose[2])
    c[2] = pose[2] + float(np.clip(dy, -0.05, 0.05))
    return c


def candidates(ex, pose, start) -> list[Candidate]:
    path = ex.path
    s0, _ = path.project(pose[:2])
    out = []

    def frame(s):
        p = path.at(s)
        i = int(np.clip(np.searchsorted(path.cum, s, side="right") - 1, 0, len(path.seg_len) - 1))
        u = path.seg_dir[i]
        return p, u, np.array([-u[1], u[0]])

    # signed lateral offset of the TCP from the path
    p0, u0, n0 = frame(s0)
    lat0 = float((pose[:2] - p0[:2]) @ n0)

    def make(label, a, lat, dyaw=0.0, accept=math.inf):
        """``accept``: progress (m) above which this candidate is executed without
        simulating the rest (the speed ladder: fastest first)."""
        p, u, n = frame(s0 + a)
        lat = float(np.clip(lat, -0.035, 0.035))
        xy = p[:2] + lat * n
        yaw = float(np.clip(wrap(p[2] + dyaw), -math.pi / 3, math.pi / 3))
        out.append(Candidate(label, np.array([xy[0], xy[1], yaw]), accept=accept))

    if ex.phase in ("reenter", "give_up"):
        make("advance", MAX_CHUNK_MOVE, 0.3 * lat0, accept=0.014)
        make("advance_slow", 0.025, 0.5 * lat0, accept=0.007)
        for sgn, tag in ((1, "L"), (-1, "R")):
            make(f"diag{tag}", 0.02, lat0 + sgn * 0.010)
    elif ex.phase in ("retract", "home", "extract", "drop"):
        # speed ladder: the fastest pull the seal and the force budget allow
        if pose[0] < -0.01:  # out of the shelf: carry at up to 7.5 cm/s
            make("advance_out", MAX_CHUNK_MOVE, 0.5 * lat0, accept=0.5 * RETRACT_STEP)
        for step in RETRACT_LADDER:
            make(f"advance_{round(1000 * step)}mm", step, 0.5 * lat0, accept=0.5 * step)
        make("advance_slow", 0.008, 0.7 * lat0)
        make("creep", 0.004, 0.8 * lat0)
        for sgn, tag in ((1, "L"), (-1, "R")):
            make(f"creep{tag}", 0.006, lat0 + sgn * 0.006)
        for sgn, tag in ((1, "L"), (-1, "R")):
            make(f"diag{tag}", 0.012, lat0 + sgn * 0.012)
            make(f"sweep{tag}", 0.004, lat0 + sgn * 0.02)
            make(f"yaw{tag}", 0.008, lat0, sgn * 0.12)
    else:
        fast = ex.free_chunks >= 1 and path.length - s0 > 0.08
        if fast:  # nothing touched: faster
            make("advance_fast", ex.fast_step, 0.3 * lat0, accept=0.75 * ex.fast_step)
        make("advance", 0.024, 0.3 * lat0, accept=0.014)
        make("advance_slow", 0.010, 0.5 * lat0, accept=math.inf if fast else 0.007)
        if path.length - s0 < 0.06:  # fine alignment onto the grasp pose
            make("fine", 0.005, 0.0)
            for sgn, tag in ((1, "L"), (-1, "R")):
                make(f"fine{tag}", 0.003, lat0 + sgn * 0.004)
        for sgn, tag in ((1, "L"), (-1, "R")):
            make(f"diag{tag}", 0.016, lat0 + sgn * 0.010)
            make(f"sweep{tag}", 0.004, lat0 + sgn * 0.012)
            make(f"yaw{tag}", 0.008, lat0, sgn * 0.15)
            make(f"back{tag}", -0.015, lat0 + sgn * 0.008)
    out.append(Candidate("relax", pose.copy()))
    return out


def search(ex, env, pose, priv, suction: bool, want_held) -> Candidate:
    start = chunk_start(ex, pose)
    tilt0 = np.asarray(priv["tilt"], dtype=np.float64)
    obj0 = np.asarray(priv["xyz"], dtype=np.float64)
    cands = candidates(ex, pose, start)
    z = Z_TRAVEL
    best = None
    max_step = MAX_CHUNK_MOVE if (ex.phase in ("reenter", "give_up") or pose[0] < 0.0) else (
        RETRACT_STEP if ex.phase in ("retract", "extract") else ex.fast_step)
    for c in cands:
        d = c.end[:2] - start[:2]
        n = float(np.linalg.norm(d))
        if n > max_step:
            c.end[:2] = start[:2] + d * (max_step / n)
        c.end[2] = start[2] + float(np.clip(wrap(c.end[2] - start[2]), -0.2, 0.2))
        c.actions = chunk_actions(start, c.end, z, suction)
        evaluate(env, c, ex.path, pose, ex.hist_net, ex.hist_peak, tilt0,
                 ex.limits, want_held,
                 0.3 if ex.phase in ("retract", "home", "extract", "drop") else 1.5,
                 obj0=obj0, shove_weight=ex.shove_weight if ex.phase == "push" else 0.0)
        ex.n_evals += 1
        if c.held > 0 and ex.phase == "push" and ex.extraction_forbidden():
            c.violation += 1.0   # it would seal an obstacle that may not be pulled out
            c.feasible = False
        if c.feasible and c.label == ex.last_label:
            c.score += 0.002  # hysteresis against left/right dithering
        if c.feasible and c.progress > c.accept:
            best = c
            break
    if best is None:
        feas = [c for c in cands if c.feasible]
        if feas:
            best = max(feas, key=lambda c: c.score)
        else:
            best = min(cands, key=lambda c: c.violation)
    commit(ex, best)
    ex.trace.append((round(ex.t, 1), ex.phase, best.label, round(best.progress, 4),
                       round(ex.path.to_go(pose), 3), round(float(best.f_net.max()), 1),
                       round(float(best.f_peak.max()), 1), best.held))
    return best


def commit(ex, c: Candidate) -> None:
    free = float(c.f_net.max()) < FREE_FORCE and float(c.f_peak.max()) < 0.3 * FREE_FORCE
    ex.free_chunks = ex.free_chunks + 1 if free else 0
    ex.cmd = c.end.copy()
    ex.last_label = c.label
    ex.hist_net = np.r_[ex.hist_net, c.f_net][-WINDOW:]
    ex.hist_peak = np.r_[ex.hist_peak, c.f_peak][-WINDOW:]
