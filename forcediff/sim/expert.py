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
   forward-right. Before each choice the three least cluttered lines (8° apart) are
   *probed*: the expert's own push search is simulated ahead along each on a copy of the
   state (:mod:`~forcediff.sim.expert_probe`), and the line whose probe gets closest to the
   grasp is taken (the first that reaches it wins).
2. **Push (snaking).** Every 0.8 s a handful of candidate motions (advance, diagonal,
   sweep, yaw, back off while shifting, relax) are simulated ahead; the expert executes the
   one making most progress along the line while the predicted forces stay under the
   warning level — pushing obstacles aside gives the sinusoidal snaking motion.
3. **Warning reaction.** When every forward candidate would pass the force budget, the
   best feasible one is a back-off / sideways re-orientation (moving away from the jammed
   cluster); the reaction is visible in the measured forces.
4. **Suction on the blocker** (the paper's "multiple suction attempts to move impeding
   obstacles aside"). Stalled for ``grab_after`` chunks with an object right in front of
   the cup, the expert tries short suction-on motions onto its face (aimed at a can's axis
   or a box face's centre); the lookahead predicts whether the cup seals. The target seals:
   go to 5. An obstacle seals: pull it straight back out of the shelf (same lookahead, the
   seal must hold), put it down outside beside the goal region (:data:`DROP_SLOTS`, at
   most ``max_extract`` per episode) and re-enter on the best line for the new poses.
5. **Re-entry.** When progress stalls for ``stall_s`` seconds the expert retracts to the
   opening and re-enters on the next line, ranked (and probed) with the current object poses.
6. **Grasp, retract, drop.** Near the target the suction is switched on; the cup seals
   (the pressure confirms, the lookahead predicts which object is held); the target is
   pulled back along the line (up to 5 cm/s) and carried to HOME_POSE with the same
   lookahead (no candidate may break the seal), held still there for ``home_dwell_s`` (or
   lifted steadily by ``home_lift_m`` over that time, so that the lift's height tells how
   far the dwell has got), then released above the goal region.

Each step above is a phase (:mod:`~forcediff.sim.expert_phases`, one small class each: plan,
push, reenter, extract, drop, release_obstacle, let_go, retract, home, settle, release,
give_up); the chunk search they move with is :mod:`~forcediff.sim.expert_motion`; this class
holds the state they share and chooses the insertion lines.

Speeds: 6 cm/s advance while the last chunk touched nothing, 3 cm/s pushing, 5 cm/s
pulling a held object inside the shelf, 7.5 cm/s outside it. ``give_up_s`` (100 s) abandons
a hopeless episode: back out and idle until the timeout.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from forcediff.schema import CONTROL_DT, make_action, quat_to_yaw
from forcediff.sim.expert_geometry import ENTRY_X, Line, Path, grasp_pose, ranked_lines
from forcediff.sim.expert_phases import DROP_SLOTS, PHASES, RETRACT_X, Tick
from forcediff.sim.expert_probe import best_probed_line
from forcediff.sim.expert_search import WINDOW, Candidate, Limits
from forcediff.task import HOME_POS_TOL, HOME_POSE

EXPERT_VERSION = "0.4"
STALL_S: float = 4.0
"""Seconds without 1 cm of progress (relaxing counts double) before re-entering elsewhere."""
GIVE_UP_S: float = 100.0
"""Sim time (s) after which an episode whose target is not held nor within 3 cm is abandoned."""
FAST_STEP: float = 0.048
"""Advance per chunk (6 cm/s) while the last chunk touched nothing much, m; else 2.4 cm."""
GRAB_AFTER: int = 1
"""Chunks without progress before the expert tries to seal the obstacle in front (0.8 s)."""
PROBE_LINES: int = 3
"""Insertion lines probed before each choice of line (:mod:`~forcediff.sim.expert_probe`)."""
PROBE_CHUNKS: int = 24
"""Longest probe along a line, 0.8 s chunks (19.2 s of sim time, plus the way to its entry)."""


def home_dwell_chunks(home_dwell_s: float, home_lift_m: float, home_settle_m: float,
                      chunk: int) -> int:
    """The dwell at home in whole chunks of ``chunk`` actions (``home_dwell_s`` rounded up),
    after checking the home settings of :class:`ScriptedExpert` (ValueError naming the bad one)."""
    if home_dwell_s < 0:
        raise ValueError(f"home_dwell_s must be >= 0 s, got {home_dwell_s}")
    n = math.ceil(round(float(home_dwell_s) / (CONTROL_DT * chunk), 6))
    if not (math.isfinite(home_lift_m) and 0.0 <= home_lift_m < HOME_POS_TOL):
        raise ValueError(f"home_lift_m must be in [0, {HOME_POS_TOL}) m (the release must stay "
                         f"at home), got {home_lift_m}")
    if home_lift_m > 0 and n == 0:
        raise ValueError("home_lift_m needs a dwell to lift over (home_dwell_s > 0)")
    if not (math.isfinite(home_settle_m) and 0.0 < home_settle_m <= HOME_POS_TOL):
        raise ValueError(f"home_settle_m must be in (0, {HOME_POS_TOL}] m (inside the home "
                         f"tolerance), got {home_settle_m}")
    return n


def held_obstacle(priv: Mapping[str, Any]) -> int:
    """Index (>= 1) of the obstacle the cup holds in the privileged state ``priv``, or -1."""
    name = priv.get("held_object")
    if name is None or priv["target_held"]:
        return -1
    return int(priv["names"].index(name))


class ScriptedExpert:
    """Privileged scripted expert (see the module docstring).

    Args:
        env: the :class:`~forcediff.sim.env.CabinetEnv` it plans with (required to act).
        chunk: actions per ``act`` call (8 = the policy's n_action_steps).
        stall_s: seconds without 1 cm of progress before retracting and re-entering.
        max_lanes: insertion lines tried (the first + re-entries); then it keeps pushing.
        limits: force budget of the lookahead (:class:`~forcediff.sim.expert_search.Limits`).
        shove_weight: cost (m per m) of shoving obstacles forward along the tool axis.
        max_extract: obstacles that may be pulled out of the shelf by suction per episode.
        release_sealed: an obstacle sealed while ``max_extract`` is used up (by accident: the
            suction is on near the grasp) is let go where it is instead of pulled out, and
            the lookahead rejects motions predicted to seal one; with ``max_extract=0`` the
            cup never carries an obstacle. False: it is pulled out anyway (past the budget).
        home_dwell_s: s the held target is kept still at HOME_POSE before the release (whole
            0.8 s chunks; 0 = release as soon as the TCP is at home).
        home_lift_m: during the dwell the commanded height rises linearly from HOME_POSE's
            by this much (m) and reaches it at the dwell's last step; the release follows
            at that height. The lift makes the dwell's progress observable (the TCP height),
            where a still dwell looks the same at its first step and its last. 0 = still.
        home_settle_m: the carry to home goes on until the TCP is within this distance (m) of
            HOME_POSE's position (and within the yaw tolerance); then the dwell (or the
            release) begins. The default is the home tolerance itself (HOME_POS_TOL): the dwell
            starts at its edge. A smaller radius makes the demonstrations arrive at home before
            they lift.
        grab_after: chunks without progress before trying to seal the obstacle in front.
        give_up_s: an episode whose target is neither held nor within 3 cm at this sim time
            is abandoned (back out, idle until the timeout; None: never). Too late for the
            ~15 s retraction anyway; collection keeps only successes, so it saves wall time.
        grab_cost: if set, line ranking counts an obstacle met head-on at most this (m²):
            it can be pulled out by suction (None: every obstacle is pushed aside).
        fast_step: advance per 0.8 s chunk (m) while the last chunk touched nothing much.
        probe_lines: lines probed (simulated ahead with the expert's own search) before each
            choice of line; <= 1 turns probing off (the least cluttered line is taken).
        probe_chunks: longest probe along a line, chunks of 0.8 s (plus the way to its entry).
        verbose: print phase changes.
    """

    name = "scripted_expert"
    version = EXPERT_VERSION
    n_obs_steps = 1

    def __init__(self, env=None, chunk: int = WINDOW, stall_s: float = STALL_S,
                 max_lanes: int = 6, limits: Limits | dict | None = None,
                 shove_weight: float = 0.0, max_extract: int = 3,
                 grab_after: int = GRAB_AFTER, give_up_s: float | None = GIVE_UP_S,
                 grab_cost: float | None = None, fast_step: float = FAST_STEP,
                 probe_lines: int = PROBE_LINES, probe_chunks: int = PROBE_CHUNKS,
                 release_sealed: bool = False, home_dwell_s: float = 0.0,
                 home_lift_m: float = 0.0, home_settle_m: float = HOME_POS_TOL,
                 verbose: bool = False):
        self.env = env
        if int(chunk) != WINDOW:
            raise ValueError(f"chunk must be {WINDOW} (the lookahead window), got {chunk}")
        self.chunk = int(chunk)
        self.stall_chunks = max(2, int(round(stall_s / (0.1 * self.chunk))))
        self.max_lanes = int(max_lanes)
        self.limits = Limits(**limits) if isinstance(limits, dict) else (limits or Limits())
        self.shove_weight = float(shove_weight)
        self.max_extract = min(int(max_extract), len(DROP_SLOTS))
        self.grab_after = int(grab_after)
        self.give_up_s = None if give_up_s is None else float(give_up_s)
        self.grab_cost = None if grab_cost is None else float(grab_cost)
        self.fast_step = float(fast_step)
        self.probe_lines = int(probe_lines)
        self.probe_chunks = int(probe_chunks)
        self.release_sealed = bool(release_sealed)
        self.home_dwell_chunks = home_dwell_chunks(home_dwell_s, home_lift_m, home_settle_m,
                                                   self.chunk)
        self.home_lift_m = float(home_lift_m)
        self.home_settle_m = float(home_settle_m)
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
        self.n_extract = 0
        self.free_chunks = 0
        """Obstacles pulled out of the shelf by suction this episode."""
        self.extract_k = -1
        self.release_chunks = 0
        self.settle_chunks = 0
        self._pose = None
        self.n_probes = 0
        """Line probes run this episode (:mod:`~forcediff.sim.expert_probe`)."""
        self.n_probe_evals = 0
        """Lookahead chunks simulated inside probes (not counted in ``n_evals``)."""

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        """The next chunk (chunk, 8): the current phase's (:mod:`~forcediff.sim.expert_phases`),
        after the phase changes this chunk's state calls for."""
        if self.env is None:
            raise RuntimeError("ScriptedExpert needs the environment it plans with: "
                               "ScriptedExpert(env=env)")
        env = getattr(self.env, "unwrapped", self.env)
        priv = info["privileged"]
        self._priv = priv
        tcp = np.asarray(obs_history["tcp_pose"][-1], dtype=np.float64)
        pose = np.array([tcp[0], tcp[1], float(quat_to_yaw(tcp[3:7]))])
        self.t = float(info.get("sim_time", 0.0))
        self._pose = pose
        if self.cmd is None:
            self.cmd = pose.copy()
        tick = Tick(env, priv, tcp, pose, held_obstacle(priv))
        for _ in range(len(PHASES)):   # a phase that hands over gets the same tick
            actions = PHASES[self.phase].step(self, tick)
            if actions is not None:
                return actions
        raise RuntimeError(f"scripted expert: no phase acted at t={self.t:.1f} s (phase {self.phase})")

    # ------------------------------------------------------------------------ planning
    def set_phase(self, phase: str) -> None:
        self.phase = phase
        self.events.append((self.t, phase))
        if self.verbose:
            print(f"[expert] t={self.t:5.1f} s {phase}")

    def _lines(self, priv, exclude=()) -> list:
        """Straight insertions ranked by the clutter in their corridor (current poses)."""
        gc = self.grab_cost if self.n_extract < self.max_extract else None
        return ranked_lines(priv, self.bias, gc, exclude)

    def plan(self, priv: Mapping[str, Any]) -> None:
        """Choose the first insertion line (:meth:`_choose_line`), then push."""
        self.tried: list[float] = []
        self._choose_line(priv)
        self.set_phase("push")

    def _choose_line(self, priv, prefix=()) -> None:
        """The next insertion line: the least cluttered one, or with probing on, the one
        among the ``probe_lines`` least cluttered (at least
        :data:`~forcediff.sim.expert_probe.PROBE_YAW_SEP` apart) whose probe
        gets closest to the grasp (the first that reaches it wins; ties go to clutter).
        ``prefix``: (x, y, yaw) waypoints the TCP passes through before the line's entry."""
        lines = self._lines(priv, self.tried[-2:])
        self.line = lines[0]
        env = getattr(self.env, "unwrapped", self.env)
        if self.probe_lines > 1 and env is not None and hasattr(env, "lookahead"):
            best = best_probed_line(self, env, lines, priv, prefix,
                                    start=prefix[0] if prefix else self._pose)
            if best is not None:
                self.line = best
        self.tried.append(self.line.grasp.yaw)
        self.grasp = self.line.grasp
        self.path = self.line.path()
        self.aim_xy = np.asarray(priv["xyz"][0, :2], dtype=np.float64).copy()
        self.best_to_go = math.inf
        self.stall = 0

    def follow_target(self, priv: Mapping[str, Any]) -> None:
        """Re-aim the current line at the target where pushing has displaced it."""
        xyz = np.asarray(priv["xyz"][0], dtype=np.float64)
        if np.linalg.norm(xyz[:2] - self.aim_xy) < 0.003:
            return
        g = grasp_pose(priv["kinds"][0], xyz, float(priv["yaw"][0]), self.line.grasp.yaw)
        self.aim_xy = xyz[:2].copy()
        self.grasp = g
        self.path = Line(g, self.line.cost).path()

    def set_retract_path(self, pose: np.ndarray) -> None:
        """Path: from ``pose`` (x, y, yaw) straight back along the grasp axis until the tip is
        at RETRACT_X - 5 mm."""
        u = self.grasp.axis
        s_back = (pose[0] - (RETRACT_X - 0.005)) / max(u[0], 1e-6)
        end = pose[:2] - s_back * u
        self.path = Path([(pose[0], pose[1], pose[2]), (end[0], end[1], self.grasp.yaw)])

    def _next_lane(self, priv) -> None:
        self.lane_i += 1
        self.set_phase("push")
        self.path = self.next_path
        self.best_to_go = math.inf
        self.stall = 0

    def track_progress(self, pose: np.ndarray, label: str, reenter: bool = True) -> None:
        """Count a pushing chunk (``label``) as progress (1 cm closer than the best so far) or a
        stall; ``reenter``: stalled for ``stall_chunks``, begin the re-entry on the next line."""
        tg = self.path.to_go(pose)
        self.closest = min(self.closest, float(np.hypot(pose[0] - self.grasp.x, pose[1] - self.grasp.y)))
        if tg < self.best_to_go - 0.01:
            self.best_to_go = tg
            self.stall = 0
        else:
            self.stall += 2 if label == "relax" else 1
        if reenter and self.stall >= self.stall_chunks and self.lane_i < self.max_lanes - 1:
            self.begin_reentry(pose)

    def track_reenter(self, pose: np.ndarray, cand: Candidate) -> None:
        """At the entry: push along the new line; blocked on the way (a dislodged object in
        front of the opening): start pushing along the new line from where the TCP is."""
        tg = self.path.to_go(pose)
        if tg < self.best_to_go - 0.01:
            self.best_to_go = tg
            self.stall = 0
        else:
            self.stall += 2 if cand.label == "relax" else 1
        if tg < 0.01 or self.stall >= self.stall_chunks:
            self._next_lane(self._priv)

    def track_retract(self, pose: np.ndarray, cand: Candidate) -> None:
        """A held target that cannot be pulled out without breaking the seal: let go and
        come in again on another line."""
        tg = self.path.to_go(pose, 0.3)
        if tg < self.best_to_go - 0.01:
            self.best_to_go = tg
            self.stall = 0
        else:
            self.stall += 2 if cand.label == "relax" else 1
        if self.stall >= self.stall_chunks:
            self.begin_reentry(pose)

    def begin_reentry(self, pose: np.ndarray, fresh: bool = False, via=None) -> None:
        """Retract along the current line to the opening, then slide to the next line
        (``fresh``: the best line for the current poses, e.g. the one just cleared by
        pulling an obstacle out; ``via``: go through this (x, y) instead of retracting)."""
        self.set_phase("reenter")
        self.extract_k = -1
        self.best_to_go = math.inf
        self.stall = 0
        u = np.array([math.cos(pose[2]), math.sin(pose[2])])
        if via is not None:
            out = np.asarray(via, dtype=np.float64)
        else:
            s_back = max(pose[0] - ENTRY_X, 0.0) / max(u[0], 1e-6)
            out = pose[:2] - s_back * u
        if fresh:
            self.tried = []
        self._choose_line(self._priv, prefix=((pose[0], pose[1], pose[2]),
                                              (out[0], out[1], pose[2])))
        self.next_path = self.path
        entry = self.next_path.w[0]
        self.path = Path([(pose[0], pose[1], pose[2]), (out[0], out[1], pose[2]),
                          (entry[0], entry[1], entry[2])])

    # ---------------------------------------------------------- pulling obstacles out
    def extraction_forbidden(self) -> bool:
        """Whether a sealed obstacle is to be let go in place (``release_sealed`` and the
        ``max_extract`` budget used up) rather than pulled out."""
        return self.release_sealed and self.n_extract >= self.max_extract

    def begin_extract(self, pose: np.ndarray, k: int) -> None:
        """An obstacle is sealed on the cup: pull it straight back out of the shelf."""
        self.n_extract += 1
        self.extract_k = int(k)
        self.set_phase("extract")
        self.set_retract_path(pose)
        self.best_to_go = math.inf
        self.stall = 0

    def near_grasp(self, pose: np.ndarray, within: float = 0.05) -> bool:
        """Whether ``pose`` is within ``within`` (m) of the path's end and 3 cm of its line."""
        s, lat = self.path.project(pose[:2])
        return self.path.length - s < within and lat < 0.03

    def give_up(self, pose: np.ndarray) -> None:
        """A hopeless episode (collection only needs successes): back out of the shelf
        along the current heading and idle there until the episode times out."""
        self.set_phase("give_up")
        u = np.array([math.cos(pose[2]), math.sin(pose[2])])
        s_back = max(pose[0] - (ENTRY_X - 0.02), 0.0) / max(u[0], 1e-6)
        out = pose[:2] - s_back * u
        self.path = Path([(pose[0], pose[1], pose[2]), (out[0], out[1], pose[2])])

    # -------------------------------------------------------------------------- search
    # ---------------------------------------------------------------- outside the shelf
    def hold_home(self, suction: bool, lift: np.ndarray | float = 0.0) -> np.ndarray:
        """A chunk at HOME_POSE, raised by ``lift`` (m; a scalar or one per step)."""
        lift = np.broadcast_to(np.asarray(lift, dtype=np.float64), (self.chunk,))
        return np.stack([make_action(HOME_POSE[0:3] + np.r_[0.0, 0.0, h], 0.0, suction) for h in lift])

    def dwell_lift(self, chunk_i: int) -> np.ndarray:
        """The lift (m) commanded at each step of the dwell's ``chunk_i``-th chunk (0-based):
        ``home_lift_m * (k + 1) / n`` at the dwell's step k of n, so the last step reaches it."""
        n = self.home_dwell_chunks * self.chunk
        k = chunk_i * self.chunk + np.arange(self.chunk)
        return self.home_lift_m * (k + 1) / n
