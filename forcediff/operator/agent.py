"""``OperatorAgent``: the demonstrator that sees only the operator's screen.

The paper's demonstrator had no external view of the scene: they saw the eye-in-hand camera,
the two tactile images, the suction pressure and the excessive-force image, and knew the task
(cabinet, home pose, speed limits). This agent decides from exactly that: the observation
history the rollout loop gives every agent (``camera``, ``tactile``, ``wrench``, ``tcp_pose``,
``pressure``) plus :mod:`forcediff.operator.knowledge`. It never reads ``info`` (no privileged
state), holds no environment and simulates nothing ahead, so it runs as well on a recorded
observation stream as live (``tests/test_operator.py`` replays one). With ``visible_pose`` it
also reads the ``visible_objects`` perception key (which objects the policy's own image shows,
and their poses while shown) for the last centimetres of ``acquire``; never anything else.

The paper's criteria, one named rule each (checked in this order every chunk, 0.4 s):

* ``carry`` — the pressure says sealed and the red target fills the view: pull it straight
  out of the shelf, carry it home, close in on home, lift 1.5 cm over 1.6 s, release.
* ``let_go`` — sealed while the red does not fill the view (an obstacle): suction off, back off.
* ``react`` — a portion of the excessive-force image warned (beyond 80 % of its threshold)
  during the last chunk: move away from the side that warns (left skin → right, right skin →
  left) and back; the net-force portion alone → back off and sidestep. The reaction is the
  next chunk, within 0.4 s of the warning (inside the paper's 0.8 s window).
* ``reenter`` — no 1 cm of progress toward the target for ``stall_s`` seconds: retract to the
  opening and re-enter in the next lane around where the target was last seen.
* ``acquire`` — the target is visible, near (wide in the image) and roughly centred: suction
  on, centre it and advance slowly until the pressure says sealed.
* ``steer`` / ``search`` — advance toward the target's estimated position (visible: from its
  bearing and the back row's known depth; never seen yet: the initial direction, +y for even
  seeds and −y for odd ones), turning the camera toward it, with a sideways snaking offset that
  alternates every chunk to push obstacles aside.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from forcediff.operator.knowledge import (
    CAMERA_BEHIND_TCP,
    MAX_SPEED_OUTSIDE,
    MAX_SPEED_SHELF,
    MAX_YAW,
    SHELF_WIDTH,
    TARGET_LANES,
    TARGET_ROW_X,
    TARGET_WIDTH,
)
from forcediff.operator.motion import limit_step, ramp, rotate
from forcediff.operator.perception import ForcePortions, TargetView, force_portions, see_target
from forcediff.safety import WARNING_FRACTION
from forcediff.schema import (
    CONTROL_DT,
    GRASP_PRESSURE_KPA,
    POSE_POS,
    POSE_QUAT,
    VISIBLE_BOX,
    VISIBLE_HALF_WIDTH,
    VISIBLE_PIXELS,
    VISIBLE_POS,
    VISIBLE_YAW,
    quat_to_yaw,
)
from forcediff.task import HOME_POSE

OPERATOR_VERSION = "0.1"
CHUNK: int = 4
"""Actions per chunk (0.4 s): the operator looks at its screen this often."""
TARGET_FACE_X: float = TARGET_ROW_X - TARGET_WIDTH / 2
"""Depth of the target's front face when it stands where the task puts it, m."""
ENTRY_X: float = -0.03
"""TCP depth at which the operator lines up before entering the shelf, m."""
WALL_MARGIN: float = 0.03
"""The TCP stays this far from a side wall inside the shelf, m."""
HELD_AHEAD: float = 0.6
"""A sealed cup holds the target only while red fills at least this fraction of the view
straight in front of the cup (:data:`~forcediff.operator.perception.CUP_PATCH`)."""
HELD_FILL: float = 0.7
"""Red filling this fraction of the whole view means the cup is at the target's face."""
CLEAR_AHEAD: float = 0.5
"""The cup's line of approach counts as clear (red straight ahead) above this red fraction."""
CENTRING_GAIN: float = 0.6
"""Fraction of the seen offset of the target's centre corrected per chunk while acquiring."""
ACQUIRE_YAW: float = 0.3
"""Largest yaw while acquiring, rad: a box seals only on a face within 20° (0.35 rad)."""
FREE_SPEEDUP: float = 1.5
"""Advance this much faster while the last chunk touched almost nothing (< 15 % of every threshold)."""
REALIGN_S: float = 1.6
"""Acquiring without 5 mm of progress this long (s) backs off to re-aim in free space."""
REALIGN_BACK: float = 0.03
"""How far (m) that back-off goes."""
SWEEP_M: float = 0.0075
"""Sideways sweep while acquiring against an obstacle in front of the target: each sweep chunk
ends this far (m) to one side of the TCP, alternating."""
SWEEP_FWD_M: float = 0.004
"""Forward part of each sweep that presses on the obstacle, m (eased with the load like a push;
the desk scale: 8 mm)."""
SWEEP_FREE_FWD_M: float = 0.004
"""Forward part of each sweep while nothing presses (the target small in the view, something
else straight ahead), m."""
ACQUIRE_DEPTH: float = 0.09
"""Acquisition starts this close (m, along x) to where the target's face stands."""
ALIGNED_BEARING: float = 0.04
"""The red region counts as centred on the cup's line within this bearing, rad."""
POSE_MIN_PIXELS: int = 12
"""The target's pose (``visible_objects``) is used only while it covers at least this many
pixels of the image (the same count below which its red does not count as visible)."""
POSE_AXIS_TOL: float = 0.002
"""With the pose: a can's axis counts as on the cup's line within this, m (the seal allows 4 mm)."""
POSE_FACE_TOL: float = 0.012
"""With the pose: a box face's centre counts as on the cup's line within this, m (the cup must
stay 8 mm inside the 3.7 cm half face)."""
POSE_FACE_YAW: float = 0.34
"""With the pose: a box face counts as faced within this yaw error, rad (the seal allows 20°,
0.349 rad)."""
POSE_SHIFT_GAIN: float = 0.5
"""With the pose: fraction of the seen sideways offset corrected per chunk (the measured TCP
lags the chunk's command, so a full correction overshoots)."""
RULES: tuple[str, ...] = ("carry", "let_go", "react", "reenter", "acquire", "steer", "search")
"""The operator's rules in the order they are checked."""


class OperatorAgent:
    """The rollout :class:`~forcediff.rollout.Agent` of the operator (see the module docstring).

    Args:
        stall_s: seconds without 1 cm of progress before re-entering elsewhere.
        snake_m: sideways amplitude of the snaking push, m.
        home_dwell_s: seconds held at home with the target before the release.
        home_lift_m: height gained steadily over the dwell, m (the release happens up there).
        home_settle_m: the dwell starts once the TCP is this close to home, m.
        push_lead_m: a push starts from the last push's command pulled to within this of the
            measured TCP, m, so that a blocked push builds force (about 10 N per cm at the desk
            scale's 1000 N/m, 30 N per cm at the paper's 3000 N/m) up to the warning instead of
            resting on the obstacle; with the eased last step a blocked push's command tops out
            near ``push_lead_m`` + 4 mm ahead of the TCP (the desk scale's 2 cm: 2.4 cm ≈ 24 N,
            between the warning's 20.8 N and F_net's 26 N).
        sweep_m: sideways reach of each diagonal sweep that pushes an obstacle in front of the
            target aside, m (alternating sides).
        sweep_fwd_m, sweep_lead_m: forward part (m, eased with the load like a push's step; 4 mm
            while nothing presses) and command lead (m, like ``push_lead_m``; 0: from the TCP)
            of each sweep that presses on the obstacle: a blocked sweep builds force like a push.
        ease_load: a push advances at its full step while the largest portion of the
            excessive-force image stays below this fraction of its threshold, at half from there,
            at a fifth from 0.25 above it (1.5x while below 0.15); at 0.8 it pushes at full step
            until the warning shows.
        visible_pose: also read the ``visible_objects`` perception key (the renderer's
            segmentation of the policy's own image) and, in the last centimetres (``acquire``
            with red straight ahead of the cup), align the cup on the target's seen axis (can)
            or face (box) while it covers at least :data:`POSE_MIN_PIXELS` pixels. False:
            pixels only.
        env: ignored (drivers build every agent with ``env=``); never stored or read.
    """

    name = "operator"
    version = OPERATOR_VERSION
    n_obs_steps = CHUNK

    def __init__(self, stall_s: float = 5.0, snake_m: float = 0.008, home_dwell_s: float = 1.6,
                 home_lift_m: float = 0.015, home_settle_m: float = 0.01, push_lead_m: float = 0.01,
                 ease_load: float = 0.3, sweep_m: float = SWEEP_M, sweep_fwd_m: float = SWEEP_FWD_M,
                 sweep_lead_m: float = 0.0, visible_pose: bool = False, env: Any = None):
        del env
        for key, v in (("stall_s", stall_s), ("home_dwell_s", home_dwell_s)):
            if not float(v) > 0:
                raise ValueError(f"OperatorAgent {key} must be > 0 s, got {v}")
        for key, v in (("snake_m", snake_m), ("home_lift_m", home_lift_m), ("home_settle_m", home_settle_m),
                       ("push_lead_m", push_lead_m), ("sweep_m", sweep_m), ("sweep_fwd_m", sweep_fwd_m),
                       ("sweep_lead_m", sweep_lead_m)):
            if not 0 <= float(v) <= 0.05:
                raise ValueError(f"OperatorAgent {key} must be in [0, 0.05] m, got {v}")
        self.stall_s, self.snake_m = float(stall_s), float(snake_m)
        self.home_dwell_s, self.home_lift_m = float(home_dwell_s), float(home_lift_m)
        self.home_settle_m, self.push_lead_m = float(home_settle_m), float(push_lead_m)
        if not 0.15 <= float(ease_load) <= WARNING_FRACTION:
            raise ValueError(f"OperatorAgent ease_load must be in [0.15, {WARNING_FRACTION}], "
                             f"got {ease_load}")
        self.ease_load, self.sweep_m = float(ease_load), float(sweep_m)
        self.sweep_fwd_m, self.sweep_lead_m = float(sweep_fwd_m), float(sweep_lead_m)
        self.visible_pose = bool(visible_pose)
        self.perception_keys: tuple[str, ...] = ("visible_objects",) if self.visible_pose else ()
        self.reset(None)

    def reset(self, seed: int | None) -> None:
        """A new episode: the initial direction comes from the seed's parity."""
        self.side = 1.0 if seed is None or int(seed) % 2 == 0 else -1.0
        self.t = 0.0                      # episode time at the current observation, s
        self.target_y: float | None = None  # where the target was last seen, m
        self.lane = 0                     # re-entries so far
        self.best_x = -math.inf
        self.progress_t = 0.0
        self.phase = "enter"
        self.snake = 1.0
        self.carry_stage = "pull"
        self.dwell_steps = 0
        self.released = False
        self.acquire_x, self.acquire_t = -math.inf, 0.0
        self.last_end: np.ndarray | None = None
        self.log: list[str] = []          # the rule that made each chunk

    # ------------------------------------------------------------------ what the operator sees
    def _look(self, obs: Mapping[str, np.ndarray]) -> dict:
        latest = {k: np.asarray(v)[-1] for k, v in obs.items()}
        portions = [force_portions(t, w) for t, w in zip(obs["tactile"], obs["wrench"])]
        worst = ForcePortions(max(p.left for p in portions), max(p.centre for p in portions),
                              max(p.right for p in portions))
        pose = latest["tcp_pose"]
        return {"xy": np.asarray(pose[POSE_POS][:2], dtype=np.float64),
                "yaw": float(quat_to_yaw(pose[POSE_QUAT])),
                "view": see_target(latest["camera"]), "forces": worst,
                "sealed": float(np.asarray(latest["pressure"]).reshape(-1)[0]) < GRASP_PRESSURE_KPA,
                "pose": seen_target_pose(latest, self.visible_pose)}

    def _update_target(self, s: dict) -> None:
        """Where the target stands (y, m), from its bearing and the back row's depth."""
        v: TargetView = s["view"]
        if not v.visible or v.touches_left and v.touches_right:
            return
        cam = s["xy"] - CAMERA_BEHIND_TCP * np.array([math.cos(s["yaw"]), math.sin(s["yaw"])])
        depth = max(TARGET_FACE_X - cam[0], 0.02)
        y = cam[1] + depth * math.tan(s["yaw"] + v.bearing)
        y = float(np.clip(y, TARGET_LANES[2] - 0.04, TARGET_LANES[0] + 0.04))
        self.target_y = y if self.target_y is None else 0.5 * (self.target_y + y)

    # ------------------------------------------------------------------ the loop's interface
    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any] | None = None) -> np.ndarray:
        """The next chunk (CHUNK, 8) from the observation history alone (``info`` unused)."""
        s = self._look(obs_history)
        if self.t == 0.0 and self.phase == "enter":
            self._update_target(s)
        last_end = self.last_end
        self.last_end = None
        rule, chunk = self._decide(s, last_end)
        self.log.append(rule)
        self.t += CHUNK * CONTROL_DT
        return chunk

    def _decide(self, s: dict, last_end) -> tuple[str, np.ndarray]:
        """The first rule that applies and its chunk; ``last_end``: where the previous chunk's
        command ended when it was a push (``steer`` / ``search``), else None."""
        if self.phase == "carry" or (s["sealed"] and s["view"].ahead > HELD_AHEAD and not self.released):
            return "carry", self._carry(s)
        if self.released:
            return "carry", self._hold(s, suction=False)
        if s["sealed"]:
            return "let_go", self._back_off(s, 0.02, 0.0, suction=False)
        if s["forces"].any_warning:
            return "react", self._react(s)
        self._update_target(s)
        self._track_progress(s)
        if self.phase == "reenter" or self.t - self.progress_t > self.stall_s:
            return "reenter", self._reenter(s)
        v = s["view"]
        near = TARGET_FACE_X - float(s["xy"][0]) < ACQUIRE_DEPTH
        if v.visible and near and v.fill > 0.04 and abs(v.bearing) < 0.35:
            self.last_end = last_end
            return "acquire", self._acquire(s)
        self.last_end = last_end
        return ("steer" if self.target_y is not None else "search"), self._advance(s)

    # ------------------------------------------------------------------ rules
    def _aim_y(self) -> float:
        """The y the operator heads for: where the target was seen, else the current lane's
        column (the initial side first)."""
        if self.target_y is not None:
            return self.target_y
        return self.side * TARGET_LANES[0] * (1, 0, -1)[self.lane % 3]

    def _lane_y(self) -> float:
        """The y of the current entry: never seen yet, the target's three possible columns
        from the initial side on; seen, its estimated y first, then alternately beside it."""
        if self.target_y is None:
            y = self.side * TARGET_LANES[0] * (1, 0, -1)[self.lane % 3]
        else:
            offsets = (0.0, 0.035, -0.035, 0.07, -0.07)
            y = self._aim_y() + self.side * offsets[self.lane % len(offsets)]
        return float(np.clip(y, -SHELF_WIDTH / 2 + WALL_MARGIN, SHELF_WIDTH / 2 - WALL_MARGIN))

    def _track_progress(self, s: dict) -> None:
        x = float(s["xy"][0])
        if x < ENTRY_X + 0.01 or x > self.best_x + 0.01:
            self.best_x = max(self.best_x, x) if x >= ENTRY_X + 0.01 else -math.inf
            self.progress_t = self.t

    def _step_len(self, s: dict, free: float) -> float:
        """How far the next chunk advances, m: ``free`` while the last chunk pushed lightly,
        1.5x that while it touched almost nothing, less the harder it pushed (``ease_load``)."""
        f = s["forces"]
        load = max(f.centre, f.left, f.right)
        if load < 0.15:
            return FREE_SPEEDUP * free
        ease = self.ease_load
        return free if load < ease else 0.5 * free if load < ease + 0.25 else 0.2 * free

    def _advance(self, s: dict) -> np.ndarray:
        """``steer`` / ``search``: toward the aim through the current lane, snaking."""
        xy, yaw = s["xy"], s["yaw"]
        aim = np.array([TARGET_FACE_X, self._aim_y()])
        if xy[0] < ENTRY_X:                        # outside: line up with the lane
            goal = np.array([ENTRY_X + 0.01, self._lane_y()])
            step = limit_step(goal - xy, MAX_SPEED_OUTSIDE * CHUNK * CONTROL_DT)
            yaw1 = turn_toward(yaw, heading_yaw(goal, aim), 0.15)
            return ramp(xy, xy + step, yaw, yaw1, HOME_POSE[2], HOME_POSE[2], False, CHUNK)
        heading = aim - xy
        dist = float(np.linalg.norm(heading))
        unit = heading / max(dist, 1e-6)
        step = unit * min(self._step_len(s, MAX_SPEED_SHELF * CHUNK * CONTROL_DT), max(dist, 0.005))
        self.snake = -self.snake
        perp = np.array([-unit[1], unit[0]]) * self.snake * self.snake_m
        if self.last_end is not None:             # keep pushing: part of the last command's lead
            xy = xy + limit_step(self.last_end - xy, self.push_lead_m)
        end = xy + step + perp
        end[1] = np.clip(end[1], -SHELF_WIDTH / 2 + WALL_MARGIN, SHELF_WIDTH / 2 - WALL_MARGIN)
        yaw1 = turn_toward(yaw, heading_yaw(xy, aim), 0.06)
        self.last_end = end
        return ramp(xy, end, yaw, yaw1, HOME_POSE[2], HOME_POSE[2], False, CHUNK)

    def _react(self, s: dict) -> np.ndarray:
        """``react``: away from the side whose portion warns, and back; net force alone: back
        off and sidestep to the snaking side."""
        f: ForcePortions = s["forces"]
        if f.warn_left and not f.warn_right:
            back, side = 0.015, -0.015
        elif f.warn_right and not f.warn_left:
            back, side = 0.015, 0.015
        else:
            back, side = 0.02, 0.01 * self.snake if not (f.warn_left and f.warn_right) else 0.0
        return self._back_off(s, back, side, suction=self.phase == "acquire")

    def _back_off(self, s: dict, back: float, side: float, suction: bool) -> np.ndarray:
        """Move ``back`` m along the end-effector's axis and ``side`` m to its left."""
        xy, yaw = s["xy"], s["yaw"]
        end = xy + rotate((-back, side), yaw)
        end[1] = np.clip(end[1], -SHELF_WIDTH / 2 + WALL_MARGIN, SHELF_WIDTH / 2 - WALL_MARGIN)
        return ramp(xy, end, yaw, yaw, HOME_POSE[2], HOME_POSE[2], suction, CHUNK)

    def _reenter(self, s: dict) -> np.ndarray:
        """``reenter``: back out along the end-effector's axis to the opening, then the next lane."""
        xy, yaw = s["xy"], s["yaw"]
        if self.phase != "reenter":
            self.phase = "reenter"
        if xy[0] <= ENTRY_X + 0.005:
            self.phase, self.lane = "enter", self.lane + 1
            self.best_x, self.progress_t = -math.inf, self.t
            return self._advance(s)
        back = min(MAX_SPEED_OUTSIDE * CHUNK * CONTROL_DT, (xy[0] - ENTRY_X) / max(math.cos(yaw), 0.5))
        end = xy + rotate((-back, 0.0), yaw)
        return ramp(xy, end, yaw, yaw, HOME_POSE[2], HOME_POSE[2], False, CHUNK)

    def _acquire(self, s: dict) -> np.ndarray:
        """``acquire``: with red straight ahead of the cup, suction on; centre the red region on
        the cup's line (turning toward it and half as much sideways, backing off 1 cm when
        pressing off-centre), then advance
        slowly until the pressure says sealed. Something else straight ahead (an obstacle in
        front of the target): suction off, sweep it aside diagonally."""
        xy, yaw, v = s["xy"], s["yaw"], s["view"]
        last_end, self.last_end = self.last_end, None
        if self.phase != "acquire":
            self.phase, self.acquire_x, self.acquire_t = "acquire", float(xy[0]), self.t
        if xy[0] > self.acquire_x + 0.005:
            self.acquire_x, self.acquire_t = float(xy[0]), self.t
        elif self.t - self.acquire_t > REALIGN_S:        # stuck short of a seal: back off, re-aim
            self.acquire_x, self.acquire_t = float(xy[0]) - REALIGN_BACK, self.t
            return self._back_off(s, REALIGN_BACK, 0.0, suction=False)
        pressing = s["forces"].centre > 0.2
        clear = v.ahead > CLEAR_AHEAD
        align = pose_alignment if clear and s["pose"] is not None else pixel_alignment
        lateral, turn, centred = align(s)
        yaw1 = float(np.clip(turn_toward(yaw, yaw + turn, 0.08), -ACQUIRE_YAW, ACQUIRE_YAW))
        if not clear and (pressing or v.fill < HELD_FILL / 2):   # an obstacle in front of it:
            self.snake = -self.snake                              # sweep it aside (sweep_chunk)
            fwd = self._step_len(s, self.sweep_fwd_m) if pressing else SWEEP_FREE_FWD_M
            chunk, end = sweep_chunk(s, yaw1, last_end if pressing else None, self.sweep_lead_m,
                                     fwd, self.snake * self.sweep_m)
            self.last_end = end if pressing else None
            return chunk
        fwd = self._step_len(s, 0.01) if centred else (-0.01 if pressing else 0.0)
        end = xy + rotate((fwd, lateral), yaw)
        return ramp(xy, end, yaw, yaw1, HOME_POSE[2], HOME_POSE[2], clear, CHUNK)

    def _carry(self, s: dict) -> np.ndarray:
        """``carry``: pull the sealed target out, carry it home, dwell lifting, release."""
        xy, yaw = s["xy"], s["yaw"]
        if self.phase != "carry":
            self.phase, self.carry_stage = "carry", "pull"
        if self.released:
            return self._hold(s, suction=False)
        if not s["sealed"] or s["view"].ahead < HELD_AHEAD:   # lost it, or it is not the target
            self.phase, self.best_x, self.progress_t = "enter", -math.inf, self.t
            return self._back_off(s, 0.02, 0.0, suction=False)
        z = HOME_POSE[2]
        if self.carry_stage == "pull":
            if xy[0] < ENTRY_X - 0.02:
                self.carry_stage = "home"
            back = 0.016 if not s["forces"].any_warning else 0.004
            end = xy + np.array([-back, 0.0])
            return ramp(xy, end, yaw, turn_toward(yaw, 0.0, 0.03), z, z, True, CHUNK)
        if self.carry_stage == "home":
            d = HOME_POSE[:2] - xy
            if float(np.linalg.norm(d)) <= self.home_settle_m:
                self.carry_stage, self.dwell_steps = "dwell", 0
            else:
                step = limit_step(d, MAX_SPEED_OUTSIDE * CHUNK * CONTROL_DT)
                return ramp(xy, xy + step, yaw, turn_toward(yaw, 0.0, 0.1), z, z, True, CHUNK)
        return self._dwell(s)

    def _dwell(self, s: dict) -> np.ndarray:
        """Hold the target at home, lifting steadily, then release it up there."""
        n_dwell = int(round(self.home_dwell_s / CONTROL_DT))
        home = HOME_POSE[:2]
        z0 = HOME_POSE[2] + self.home_lift_m * self.dwell_steps / n_dwell
        if self.dwell_steps >= n_dwell:
            self.released = True
            return self._hold(s, suction=False)
        n = min(CHUNK, n_dwell - self.dwell_steps)
        self.dwell_steps += n
        z1 = HOME_POSE[2] + self.home_lift_m * self.dwell_steps / n_dwell
        return ramp(home, home, 0.0, 0.0, z0 + (z1 - z0) / n, z1, True, n)[:n] if n else self._hold(s, True)

    def _hold(self, s: dict, suction: bool) -> np.ndarray:
        z = HOME_POSE[2] + self.home_lift_m
        return ramp(HOME_POSE[:2], HOME_POSE[:2], 0.0, 0.0, z, z, suction, CHUNK)


def heading_yaw(frm, to) -> float:
    """Yaw (rad) of the line from ``frm`` to ``to`` (x, y in m), within the yaw limit."""
    d = np.asarray(to) - np.asarray(frm)
    return float(np.clip(math.atan2(d[1], max(d[0], 0.05)), -MAX_YAW, MAX_YAW))

def turn_toward(yaw: float, goal: float, max_step: float) -> float:
    """``yaw`` turned toward ``goal`` by at most ``max_step`` (rad)."""
    return yaw + float(np.clip(goal - yaw, -max_step, max_step))

def sweep_chunk(s: dict, yaw1: float, last_end, lead: float, fwd: float,
                lateral: float) -> tuple[np.ndarray, np.ndarray]:
    """``acquire`` with something other than the target straight ahead: the diagonal sweep that
    pushes it aside, suction off, ``fwd`` m forward and ``lateral`` m to the left of the TCP
    (turning to ``yaw1`` rad), started from the previous sweep's command ``last_end`` pulled to
    within ``lead`` m of the TCP (None: from the TCP). The operator keeps the lead while it
    presses on the obstacle, so a blocked sweep builds force up to the warning (and ``react``)
    instead of resting on it. Returns the chunk (CHUNK, 8) and where its command ends (x, y)."""
    xy, yaw = s["xy"], s["yaw"]
    if last_end is not None:
        xy = xy + limit_step(last_end - xy, lead)
    end = xy + rotate((fwd, lateral), yaw)
    return ramp(xy, end, yaw, yaw1, HOME_POSE[2], HOME_POSE[2], False, CHUNK), end

def pixel_alignment(s: dict) -> tuple[float, float, bool]:
    """(sideways shift m, turn rad, centred) that put the red region's centre on the cup's
    line: turn toward it and shift half as much sideways (at most 5 mm)."""
    xy, yaw, v = s["xy"], s["yaw"], s["view"]
    if v.touches_left and v.touches_right:
        return 0.0, 0.0, True
    depth = max(TARGET_FACE_X - float(xy[0]), 0.0) / max(math.cos(yaw), 0.5)
    to_axis = min(v.range_m, depth) + CAMERA_BEHIND_TCP + TARGET_WIDTH / 2
    lateral = 0.5 * float(np.clip(CENTRING_GAIN * to_axis * math.tan(v.bearing), -0.01, 0.01))
    return lateral, CENTRING_GAIN * v.bearing, abs(v.bearing) < ALIGNED_BEARING

def pose_alignment(s: dict) -> tuple[float, float, bool]:
    """(sideways shift m, turn rad, centred) from the target's seen pose: the cup's line
    onto the target's centre (a can's axis, a box's middle), turning toward it (at most
    0.08 rad a chunk) and shifting by half of what is left (at most 5 mm); a box counts as
    faced while the line is within :data:`POSE_FACE_YAW` of one of its face normals."""
    xy, yaw, pose = s["xy"], s["yaw"], s["pose"]
    d = pose["xy"] - xy
    turn = float(np.clip(math.atan2(*rotate(d, -yaw)[::-1]), -0.08, 0.08))
    yaw1 = float(np.clip(yaw + turn, -ACQUIRE_YAW, ACQUIRE_YAW))
    left = float(rotate(d, -yaw1)[1])       # the target's centre left of the new cup line
    shift = float(np.clip(POSE_SHIFT_GAIN * left, -0.005, 0.005))
    if pose["box"]:
        quarter = math.pi / 2
        off_face = (yaw1 - pose["yaw"] + quarter / 2) % quarter - quarter / 2
        return shift, yaw1 - yaw, abs(off_face) < POSE_FACE_YAW and abs(left) < POSE_FACE_TOL
    return shift, yaw1 - yaw, abs(left) < POSE_AXIS_TOL


def seen_target_pose(latest: Mapping[str, np.ndarray], visible_pose: bool) -> dict | None:
    """The target's pose from ``visible_objects`` (row 0) of the last observation ``latest``
    while it covers enough of the image and ``visible_pose`` is on, else None: x, y (m), yaw
    (rad), half width (m), box."""
    table = latest.get("visible_objects") if visible_pose else None
    if table is None:
        if visible_pose:
            raise KeyError("OperatorAgent(visible_pose=True) needs the 'visible_objects' "
                           "observation key (the rollout loop asks the env for it)")
        return None
    row = np.asarray(table, dtype=np.float64)[0]
    if not row[VISIBLE_PIXELS] >= POSE_MIN_PIXELS:
        return None
    return {"xy": row[VISIBLE_POS][:2].copy(), "yaw": float(row[VISIBLE_YAW]),
            "half": float(row[VISIBLE_HALF_WIDTH]), "box": bool(row[VISIBLE_BOX] > 0.5)}
