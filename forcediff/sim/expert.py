"""The scripted expert: plays the paper's teleoperator (§V.C) in simulation.

``ScriptedExpert(env)`` implements the rollout :class:`~forcediff.rollout.Agent` protocol
(``n_obs_steps = 1``; ``act`` returns chunks of ``chunk`` = 8 actions, like the policy's
n_action_steps). It acts only through the 8-d action; the lookahead it uses to *choose* a
motion runs on a copy of the state (``env.lookahead()``), and every executed motion goes
through ``env.step`` via the rollout loop.

Behaviour (the paper's criteria, with privileged state for deciding):

1. **Line.** The target sits in the back row; the whole end-effector slides along one
   straight insertion line onto the target's face (cans: the cup's approach line through
   the axis, yaw within ±48°; boxes: within 18° of a face normal), the line with least
   clutter in the corridor swept by the plate and the wider wrist mount
   (:func:`~forcediff.sim.expert_geometry.corridor_cost`); on a tie the initial bias
   alternates +y (even seeds) / -y (odd seeds), as the operator alternated forward-left and
   forward-right.
2. **Push (snaking).** Every 0.8 s a handful of candidate motions (advance, diagonal,
   sweep, yaw, back off while shifting, relax) are simulated ahead; the expert executes the
   one making most progress along the line while the predicted forces stay under the
   warning level — pushing obstacles aside gives the sinusoidal snaking motion.
3. **Warning reaction.** When every forward candidate would pass the force budget, the
   best feasible one is a back-off / sideways re-orientation (moving away from the jammed
   cluster); the reaction is visible in the measured forces.
4. **Re-entry.** When progress stalls for ``stall_s`` seconds the expert retracts to the
   opening and re-enters on the next line, ranked with the current object poses.
5. **Grasp, retract, drop.** Near the target the suction is switched on; the cup seals
   (the pressure confirms, the lookahead predicts which object is held); the target is
   pulled back along the line and carried to HOME_POSE with the same lookahead (no
   candidate may break the seal), then released above the goal region.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from forcediff.schema import make_action, quat_to_yaw
from forcediff.sim.expert_geometry import (
    ENTRY_X,
    Line,
    Path,
    grasp_pose,
    insertion_lines,
    wrap,
)
from forcediff.sim.expert_search import WINDOW, Candidate, Limits, chunk_actions, evaluate
from forcediff.task import HOME_POSE, at_home

EXPERT_VERSION = "0.1"
Z_TRAVEL: float = float(HOME_POSE[2])
"""TCP height during the whole episode, m (the plate's mid-height on the objects)."""
RETRACT_X: float = -0.09
"""The retraction ends with the tip here (m), the held target clear of the opening."""
MAX_CHUNK_MOVE: float = 0.06
"""Largest commanded move per 0.8 s chunk out of contact, m (7.5 cm/s); 3 cm in the shelf."""
MAX_LEAD: float = 0.004
"""Largest distance (m) a new chunk starts from the measured TCP (caps the stored spring
force of the compliant drive at ~12 N)."""


class ScriptedExpert:
    """Privileged scripted expert (see the module docstring).

    Args:
        env: the :class:`~forcediff.sim.env.CabinetEnv` it plans with (required to act).
        chunk: actions per ``act`` call (8 = the policy's n_action_steps).
        stall_s: seconds without 1 cm of progress before retracting and re-entering.
        max_lanes: insertion lines tried (the first + re-entries); then it keeps pushing.
        limits: force budget of the lookahead (:class:`~forcediff.sim.expert_search.Limits`).
        shove_weight: cost (m per m) of shoving obstacles forward along the tool axis.
        verbose: print phase changes.
    """

    name = "scripted_expert"
    version = EXPERT_VERSION
    n_obs_steps = 1

    def __init__(self, env=None, chunk: int = WINDOW, stall_s: float = 4.8,
                 max_lanes: int = 6, limits: Limits | dict | None = None,
                 shove_weight: float = 0.0, verbose: bool = False):
        self.env = env
        if int(chunk) != WINDOW:
            raise ValueError(f"chunk must be {WINDOW} (the lookahead window), got {chunk}")
        self.chunk = int(chunk)
        self.stall_chunks = max(2, int(round(stall_s / (0.1 * self.chunk))))
        self.max_lanes = int(max_lanes)
        self.limits = Limits(**limits) if isinstance(limits, dict) else (limits or Limits())
        self.shove_weight = float(shove_weight)
        self.verbose = bool(verbose)
        self.reset(None)

    # ------------------------------------------------------------------------------ API
    def reset(self, seed: int | None) -> None:
        self.seed = seed
        self.bias = 1 if (seed is None or int(seed) % 2 == 0) else -1
        self.phase = "plan"
        self.lane_i = 0
        self.path: Path | None = None
        self.cmd: np.ndarray | None = None
        self.hist_net = np.zeros(WINDOW)
        self.hist_peak = np.zeros(WINDOW)
        self.best_to_go = math.inf
        self.stall = 0
        self.release_steps = 0
        self.last_label = ""
        self.events: list[tuple[float, str]] = []
        self.trace: list[tuple] = []
        self.n_evals = 0
        self.closest = math.inf
        """Closest the TCP came to a planned grasp pose while pushing, m."""
        self.t = 0.0

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        if self.env is None:
            raise RuntimeError("ScriptedExpert needs the environment it plans with: "
                               "ScriptedExpert(env=env)")
        env = getattr(self.env, "unwrapped", self.env)
        priv = info["privileged"]
        self._priv = priv
        tcp = np.asarray(obs_history["tcp_pose"][-1], dtype=np.float64)
        pose = np.array([tcp[0], tcp[1], float(quat_to_yaw(tcp[3:7]))])
        self.t = float(info.get("sim_time", 0.0))
        if self.cmd is None:
            self.cmd = pose.copy()
        if self.phase == "plan":
            self._plan(priv)
        if self.phase == "push" and priv["target_held"]:
            self._set_phase("retract")
            self._retract_path(pose)
            self.best_to_go = math.inf
            self.stall = 0
        if self.phase == "retract" and tcp[0] < RETRACT_X + 0.01:
            self._set_phase("home")
            self.path = Path([(pose[0], pose[1], pose[2]),
                              (HOME_POSE[0], HOME_POSE[1], 0.0)])
        if self.phase == "home" and at_home(tcp) and priv["target_held"]:
            self._set_phase("release")
        if self.phase in ("retract", "home") and not priv["target_held"]:
            # lost the target: back out and go in again
            self._begin_reentry(pose)
        if self.phase == "release":
            return self._hold_home(suction=False)
        if self.phase == "push":
            self._follow_target(priv)
        holding = self.phase in ("retract", "home")
        suction = holding or (self.phase == "push" and self._near_grasp(pose))
        want = 0 if holding else None
        cand = self._search(env, pose, priv, suction, want)
        if self.phase == "reenter" and self.path.to_go(pose) < 0.01:
            self._next_lane(priv)
        elif self.phase == "push":
            self._track_progress(pose, cand.label)
        elif self.phase == "retract":
            self._track_retract(pose, cand)
        return cand.actions

    # ------------------------------------------------------------------------ planning
    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        self.events.append((self.t, phase))
        if self.verbose:
            print(f"[expert] t={self.t:5.1f} s {phase}")

    def _lines(self, priv, exclude=()) -> list:
        """Straight insertions ranked by the clutter in their corridor (current poses)."""
        from forcediff.sim.objects import OBJECT_KINDS

        xyz = np.asarray(priv["xyz"], dtype=np.float64)
        kinds = priv["kinds"]
        r = np.array([OBJECT_KINDS[k].radius for k in kinds[1:]])
        offs = (0.0,) if OBJECT_KINDS[kinds[0]].shape == "can" else (-0.015, 0.0, 0.015)
        lines = insertion_lines(kinds[0], xyz[0], float(priv["yaw"][0]), xyz[1:, :2], r,
                                self.bias, offsets=offs)
        out = [ln for ln in lines
               if all(abs(wrap(ln.grasp.yaw - y)) > math.radians(5.0) for y in exclude)]
        if not (out or lines):  # nothing clears the walls (a displaced target): head-on
            g = grasp_pose(kinds[0], xyz[0], float(priv["yaw"][0]), 0.0)
            return [Line(g, math.inf)]
        return out or lines

    def _plan(self, priv) -> None:
        self.tried: list[float] = []
        self._choose_line(priv)
        self._set_phase("push")

    def _choose_line(self, priv) -> None:
        lines = self._lines(priv, self.tried[-2:])
        self.line = lines[0]
        self.tried.append(self.line.grasp.yaw)
        self.grasp = self.line.grasp
        self.path = self.line.path()
        self.aim_xy = np.asarray(priv["xyz"][0, :2], dtype=np.float64).copy()
        self.best_to_go = math.inf
        self.stall = 0

    def _follow_target(self, priv) -> None:
        """Re-aim the current line at the target where pushing has displaced it."""
        xyz = np.asarray(priv["xyz"][0], dtype=np.float64)
        if np.linalg.norm(xyz[:2] - self.aim_xy) < 0.003:
            return
        g = grasp_pose(priv["kinds"][0], xyz, float(priv["yaw"][0]), self.line.grasp.yaw)
        self.aim_xy = xyz[:2].copy()
        self.grasp = g
        self.path = Line(g, self.line.cost).path()

    def _retract_path(self, pose) -> None:
        u = self.grasp.axis
        s_back = (pose[0] - (RETRACT_X - 0.005)) / max(u[0], 1e-6)
        end = pose[:2] - s_back * u
        self.path = Path([(pose[0], pose[1], pose[2]), (end[0], end[1], self.grasp.yaw)])

    def _next_lane(self, priv) -> None:
        self.lane_i += 1
        self._set_phase("push")
        self.path = self.next_path
        self.best_to_go = math.inf
        self.stall = 0

    def _track_progress(self, pose, label: str) -> None:
        tg = self.path.to_go(pose)
        self.closest = min(self.closest, float(np.hypot(pose[0] - self.grasp.x, pose[1] - self.grasp.y)))
        if tg < self.best_to_go - 0.01:
            self.best_to_go = tg
            self.stall = 0
        else:
            self.stall += 2 if label == "relax" else 1
        if self.stall >= self.stall_chunks and self.lane_i < self.max_lanes - 1:
            self._begin_reentry(pose)

    def _track_retract(self, pose, cand) -> None:
        """A held target that cannot be pulled out without breaking the seal: let go and
        come in again on another line."""
        tg = self.path.to_go(pose, 0.3)
        if tg < self.best_to_go - 0.01:
            self.best_to_go = tg
            self.stall = 0
        else:
            self.stall += 2 if cand.label == "relax" else 1
        if self.stall >= self.stall_chunks:
            self._begin_reentry(pose)

    def _begin_reentry(self, pose) -> None:
        """Retract along the current line to the opening, then slide to the next line."""
        self._set_phase("reenter")
        u = np.array([math.cos(pose[2]), math.sin(pose[2])])
        s_back = max(pose[0] - ENTRY_X, 0.0) / max(u[0], 1e-6)
        out = pose[:2] - s_back * u
        self._choose_line(self._priv)
        self.next_path = self.path
        entry = self.next_path.w[0]
        self.path = Path([(pose[0], pose[1], pose[2]), (out[0], out[1], pose[2]),
                          (entry[0], entry[1], entry[2])])

    def _near_grasp(self, pose) -> bool:
        s, lat = self.path.project(pose[:2])
        return self.path.length - s < 0.05 and lat < 0.03

    # -------------------------------------------------------------------------- search
    def _start(self, pose) -> np.ndarray:
        """Start of the next chunk: the last command, pulled to within MAX_LEAD of the TCP."""
        c = self.cmd.copy()
        d = c[:2] - pose[:2]
        n = float(np.linalg.norm(d))
        if n > MAX_LEAD:
            c[:2] = pose[:2] + d * (MAX_LEAD / n)
        dy = wrap(c[2] - pose[2])
        c[2] = pose[2] + float(np.clip(dy, -0.05, 0.05))
        return c

    def _candidates(self, pose, start) -> list[Candidate]:
        path = self.path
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

        def make(label, a, lat, dyaw=0.0):
            p, u, n = frame(s0 + a)
            lat = float(np.clip(lat, -0.035, 0.035))
            xy = p[:2] + lat * n
            yaw = float(np.clip(wrap(p[2] + dyaw), -math.pi / 3, math.pi / 3))
            out.append(Candidate(label, np.array([xy[0], xy[1], yaw])))

        if self.phase == "reenter":
            make("advance", 0.05, 0.3 * lat0)
            make("advance_slow", 0.025, 0.5 * lat0)
            for sgn, tag in ((1, "L"), (-1, "R")):
                make(f"diag{tag}", 0.02, lat0 + sgn * 0.010)
        elif self.phase in ("retract", "home"):
            make("advance", 0.016, 0.5 * lat0)
            make("advance_slow", 0.008, 0.7 * lat0)
            make("creep", 0.004, 0.8 * lat0)
            for sgn, tag in ((1, "L"), (-1, "R")):
                make(f"creep{tag}", 0.006, lat0 + sgn * 0.006)
            for sgn, tag in ((1, "L"), (-1, "R")):
                make(f"diag{tag}", 0.012, lat0 + sgn * 0.012)
                make(f"sweep{tag}", 0.004, lat0 + sgn * 0.02)
                make(f"yaw{tag}", 0.008, lat0, sgn * 0.12)
        else:
            make("advance", 0.024, 0.3 * lat0)
            make("advance_slow", 0.010, 0.5 * lat0)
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

    def _search(self, env, pose, priv, suction: bool, want_held) -> Candidate:
        start = self._start(pose)
        tilt0 = np.asarray(priv["tilt"], dtype=np.float64)
        obj0 = np.asarray(priv["xyz"], dtype=np.float64)
        cands = self._candidates(pose, start)
        z = Z_TRAVEL
        best = None
        max_step = MAX_CHUNK_MOVE if (self.phase == "reenter" or pose[0] < 0.0) else 0.03
        for i, c in enumerate(cands):
            d = c.end[:2] - start[:2]
            n = float(np.linalg.norm(d))
            if n > max_step:
                c.end[:2] = start[:2] + d * (max_step / n)
            c.end[2] = start[2] + float(np.clip(wrap(c.end[2] - start[2]), -0.2, 0.2))
            c.actions = chunk_actions(start, c.end, z, suction)
            evaluate(env, c, self.path, pose, self.hist_net, self.hist_peak, tilt0,
                     self.limits, want_held, 0.3 if self.phase in ("retract", "home") else 1.5,
                     obj0=obj0, shove_weight=self.shove_weight if self.phase == "push" else 0.0)
            self.n_evals += 1
            if c.feasible and c.label == self.last_label:
                c.score += 0.002  # hysteresis against left/right dithering
            if i < 2 and c.feasible and c.progress > (0.014, 0.007)[i]:
                best = c
                break
        if best is None:
            feas = [c for c in cands if c.feasible]
            if feas:
                best = max(feas, key=lambda c: c.score)
            else:
                best = min(cands, key=lambda c: c.violation)
        self._commit(best)
        self.trace.append((round(self.t, 1), self.phase, best.label, round(best.progress, 4),
                           round(self.path.to_go(pose), 3), round(float(best.f_net.max()), 1),
                           round(float(best.f_peak.max()), 1), best.held))
        return best

    def _commit(self, c: Candidate) -> None:
        self.cmd = c.end.copy()
        self.last_label = c.label
        self.hist_net = np.r_[self.hist_net, c.f_net][-WINDOW:]
        self.hist_peak = np.r_[self.hist_peak, c.f_peak][-WINDOW:]

    # ---------------------------------------------------------------- outside the shelf
    def _hold_home(self, suction: bool) -> np.ndarray:
        a = make_action(HOME_POSE[0:3], 0.0, suction)
        return np.repeat(a[None], self.chunk, axis=0)
