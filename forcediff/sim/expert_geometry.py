"""Geometry of the scripted expert's plan: grasp poses, lanes and reference paths.

All positions are in the cabinet frame (m): x into the cabinet from the opening, y to the
left wall, yaw about +z (rad, 0 = looking into the cabinet). A *path* is a polyline of
``(x, y, yaw)`` waypoints the TCP should follow; :class:`Path` measures the distance still
to go from any TCP pose, which is the progress measure of the expert's lookahead search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from forcediff.sim.objects import OBJECT_KINDS
from forcediff.sim.scene import CABINET_WIDTH, CELL_DEPTH, CELL_WIDTH, GRID_COLS, GRID_ROWS

CUP_STANDOFF: float = 0.002
"""Distance (m) from the target's surface at which the grasp pose puts the cup."""
PREGRASP: float = 0.035
"""The final straight approach along the cup axis, m."""
MAX_GRASP_YAW: float = math.radians(18.0)
"""Largest yaw of the final approach off the face normal (the cup seals within 20°)."""
ENTRY_X: float = -0.03
"""x of the lane entry point in front of the opening, m."""
LANE_MARGIN: float = 0.016
"""Closest a lane may run to a side wall (centre of the 2.5 cm plate), m."""


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Grasp:
    """Where the cup meets the target: TCP (x, y), yaw, and the approach axis (unit xy)."""

    x: float
    y: float
    yaw: float

    @property
    def axis(self) -> np.ndarray:
        return np.array([math.cos(self.yaw), math.sin(self.yaw)])

    def back(self, d: float) -> np.ndarray:
        """The point ``d`` m behind the grasp pose along the approach axis, (2,)."""
        return np.array([self.x, self.y]) - d * self.axis


def grasp_pose(kind: str, xyz: np.ndarray, yaw_obj: float, approach_yaw: float) -> Grasp:
    """The grasp pose on a target of ``kind`` at ``xyz`` (its yaw ``yaw_obj``).

    Cans: the cup's approach line through the axis at ``approach_yaw``. Boxes: the face whose
    outward normal is closest to ``-approach direction``; the approach yaw is clipped to
    within :data:`MAX_GRASP_YAW` of that face's inward normal and aimed at the face centre.
    """
    spec = OBJECT_KINDS[kind]
    c = np.asarray(xyz[:2], dtype=np.float64)
    if spec.shape == "can":
        th = approach_yaw
        p = c - (spec.radius + CUP_STANDOFF) * np.array([math.cos(th), math.sin(th)])
        return Grasp(float(p[0]), float(p[1]), float(th))
    # box: pick the face facing the approach (face inward normals at yaw_obj + k pi/2)
    best = None
    for k in range(4):
        n_in = wrap(yaw_obj + k * math.pi / 2)  # direction from face into the box
        d = abs(wrap(approach_yaw - n_in))
        if best is None or d < best[0]:
            best = (d, n_in)
    n_in = best[1]
    th = n_in + float(np.clip(wrap(approach_yaw - n_in), -MAX_GRASP_YAW, MAX_GRASP_YAW))
    # aim the cup at the face centre along th: the face plane is at distance h from c
    h = spec.radius + CUP_STANDOFF
    u = np.array([math.cos(th), math.sin(th)])
    nvec = np.array([math.cos(n_in), math.sin(n_in)])
    # point on the line c - s u that lies on the plane (p - c) . nvec = -h
    s = h / max(float(u @ nvec), 1e-6)
    p = c - s * u
    return Grasp(float(p[0]), float(p[1]), float(th))


class Path:
    """A polyline of (x, y, yaw) waypoints with distance-to-go and carrot look-ups."""

    def __init__(self, waypoints):
        w = np.asarray(waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
            raise ValueError(f"path waypoints must be (n >= 2, 3) (x, y, yaw), got {w.shape}")
        self.w = w
        seg = np.diff(w[:, :2], axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_len = np.maximum(self.seg_len, 1e-9)
        self.seg_dir = seg / self.seg_len[:, None]
        self.cum = np.r_[0.0, np.cumsum(self.seg_len)]
        self.length = float(self.cum[-1])

    def project(self, xy) -> tuple[float, float]:
        """(arclength s of the closest point, lateral distance to it), m."""
        p = np.asarray(xy, dtype=np.float64)[:2]
        best = (math.inf, 0.0)
        for i in range(len(self.seg_len)):
            a = self.w[i, :2]
            t = float(np.clip((p - a) @ self.seg_dir[i], 0.0, self.seg_len[i]))
            q = a + t * self.seg_dir[i]
            dist = float(np.linalg.norm(p - q))
            if dist < best[0] - 1e-12:
                best = (dist, self.cum[i] + t)
        return best[1], best[0]

    def at(self, s: float) -> np.ndarray:
        """(x, y, yaw) at arclength s (clipped to the path); yaw interpolated per segment."""
        s = float(np.clip(s, 0.0, self.length))
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg_len) - 1))
        f = (s - self.cum[i]) / self.seg_len[i]
        xy = self.w[i, :2] + (s - self.cum[i]) * self.seg_dir[i]
        yaw = self.w[i, 2] + f * wrap(self.w[i + 1, 2] - self.w[i, 2])
        return np.array([xy[0], xy[1], yaw])

    def to_go(self, pose, lateral_weight: float = 1.5, yaw_weight: float = 0.03) -> float:
        """Distance still to go from a TCP pose (x, y, yaw): remaining arclength + weighted
        lateral error + weighted yaw error (m-equivalent)."""
        s, lat = self.project(pose[:2])
        yaw_ref = self.at(s)[2]
        return (self.length - s) + lateral_weight * lat + yaw_weight * abs(wrap(pose[2] - yaw_ref)) / 0.1


def lane_y(target_y: float, side: int) -> float:
    """y of the lane on the column boundary beside the target (side +1: +y, -1: -y)."""
    y = target_y + side * CELL_WIDTH / 2
    lim = CABINET_WIDTH / 2 - LANE_MARGIN
    return float(np.clip(y, -lim, lim))


def approach_path(lane: float, grasp: Grasp, x_merge: float) -> Path:
    """Entry -> along the lane at y = ``lane`` to ``x_merge`` -> pre-grasp -> grasp."""
    pre = grasp.back(PREGRASP)
    x_merge = min(x_merge, pre[0] - 0.01)
    wps = [(ENTRY_X, lane, 0.0), (x_merge, lane, 0.0), (pre[0], pre[1], grasp.yaw),
           (grasp.x, grasp.y, grasp.yaw)]
    return Path(wps)


def diagonal_yaw(lane: float, target_xy, x_merge: float) -> float:
    """Yaw of the straight line from the lane's merge point to the target centre."""
    return math.atan2(target_xy[1] - lane, target_xy[0] - x_merge)


def lane_room(cells, kinds, lane: float, rows=range(GRID_ROWS - 1)) -> float:
    """Room score of a lane (higher = easier): per row, the lateral slack of the row
    (wall-to-wall width minus the objects' widths) capped at one cell, summed over rows, plus
    a bonus for empty cells touching the lane. Cells and kinds index the scene's objects."""
    score = 0.0
    occ = {}
    for c, k in zip(cells, kinds):
        occ[tuple(c)] = k
    for r in rows:
        widths = [2 * OBJECT_KINDS[occ[(c, r)]].radius for c in range(GRID_COLS) if (c, r) in occ]
        slack = CABINET_WIDTH - sum(widths)
        score += min(slack, CELL_WIDTH)
        # columns touching the lane (the plate at `lane` overlaps cells within 1.25 cm)
        for c in range(GRID_COLS):
            y0 = CABINET_WIDTH / 2 - c * CELL_WIDTH
            y1 = y0 - CELL_WIDTH
            if y1 - 0.02 <= lane <= y0 + 0.02 and (c, r) not in occ:
                score += 0.02
    return score


def row_of(x: float) -> int:
    return int(np.clip(x // CELL_DEPTH, 0, GRID_ROWS - 1))


PLATE_HALF: float = 0.0125
"""Half thickness of the end-effector plate, m."""
MOUNT_HALF_Y: float = 0.025
"""Half width of the wrist mount, m."""
MOUNT_FROM: float = 0.25
"""Distance behind the tip where the wrist mount starts, m."""
MOUNT_TO: float = 0.35
"""... and ends, m."""
NEAR_TIP: float = 0.09
"""Obstacles within this distance behind the grasp pose count NEAR_TIP_WEIGHT times, m."""
NEAR_TIP_WEIGHT: float = 3.0
GRAB_LAT: float = 0.6
"""An obstacle whose centre lies within this fraction of its radius of a line is met
head-on by the cup (sealable and pulled out rather than pushed aside)."""


@dataclass(frozen=True)
class Line:
    """A straight insertion: the end-effector slides along yaw ``grasp.yaw`` to ``grasp``."""

    grasp: Grasp
    cost: float

    def path(self) -> Path:
        """Entry in front of the opening -> pre-grasp -> grasp, at constant yaw."""
        g = self.grasp
        u = g.axis
        pre = g.back(PREGRASP)
        s_entry = (g.x - ENTRY_X) / max(u[0], 1e-6)
        entry = np.array([g.x, g.y]) - s_entry * u
        return Path([(entry[0], entry[1], g.yaw), (pre[0], pre[1], g.yaw), (g.x, g.y, g.yaw)])


def corridor_cost(grasp: Grasp, obj_xy: np.ndarray, obj_r: np.ndarray,
                  grab_cost: float | None = None) -> float:
    """Clutter a straight insertion to ``grasp`` must push aside: for every obstacle, the
    lateral push (m) that clears the swept corridor (the plate within MOUNT_FROM of the tip,
    the wider mount behind it), squared and summed; inf if the end-effector would hit a wall.

    Args:
        obj_xy: (n, 2) obstacle centres, m (the target excluded).
        obj_r: (n,) obstacle radii (half side for boxes), m.
        grab_cost: if given, an obstacle the plate meets head-on (its centre within
            GRAB_LAT x its radius of the line, ahead of the wrist mount) costs at most this:
            the cup can seal on it and pull it out instead of pushing it aside.
    """
    u = grasp.axis
    n = np.array([-u[1], u[0]])
    tip = np.array([grasp.x, grasp.y])
    half_w = CABINET_WIDTH / 2
    # wall check along the inserted length inside the cabinet
    for s, hw in ((0.0, PLATE_HALF), (MOUNT_FROM, MOUNT_HALF_Y), (MOUNT_TO, MOUNT_HALF_Y)):
        p = tip - s * u
        if p[0] > 0.0 and abs(p[1]) + hw * abs(u[0]) > half_w - 0.003:
            return math.inf
    # where the line crosses the opening
    s_open = tip[0] / max(u[0], 1e-6)
    y_open = tip[1] - s_open * u[1]
    if abs(y_open) > half_w - PLATE_HALF - 0.003:
        return math.inf
    rel = obj_xy - tip
    along = -(rel @ u)  # distance behind the tip
    lat = np.abs(rel @ n)
    hw = np.where(along > MOUNT_FROM, MOUNT_HALF_Y, PLATE_HALF)
    inside = (along > -obj_r) & (obj_xy[:, 0] > -0.01) & (along < min(MOUNT_TO, s_open) + obj_r)
    push = np.where(inside, np.maximum(obj_r + hw - lat, 0.0), 0.0)
    cost = push ** 2
    if grab_cost is not None:
        head_on = inside & (lat < GRAB_LAT * obj_r) & (along < MOUNT_FROM)
        cost = np.where(head_on, np.minimum(cost, grab_cost), cost)
    # blockers next to the target sit in packed rows against the back wall: hardest to move
    weight = np.where(along < NEAR_TIP, NEAR_TIP_WEIGHT, 1.0)
    return float((weight * cost).sum())


def insertion_lines(kind: str, target_xyz, target_yaw: float, obj_xy, obj_r, bias: int,
                    yaws=None, offsets=(0.0,), grab_cost: float | None = None) -> list[Line]:
    """Candidate straight insertions to the target, best (least clutter) first; ties broken
    toward the seed's initial bias (+1: lines entering from +y, i.e. heading forward-right
    less... the bias side is where the line's entry lies)."""
    if yaws is None:
        yaws = np.radians(np.arange(-48.0, 48.1, 4.0))
    spec = OBJECT_KINDS[kind]
    out = []
    for th in yaws:
        for off in offsets:
            g = grasp_pose(kind, target_xyz, target_yaw, float(th))
            if spec.shape != "can":
                # box: keep the face's lateral aim offset within the seal margin
                if abs(wrap(g.yaw - th)) > 1e-6:
                    continue
            if off:
                nn = np.array([-math.sin(g.yaw), math.cos(g.yaw)])
                g = Grasp(g.x + off * nn[0], g.y + off * nn[1], g.yaw)
            c = corridor_cost(g, obj_xy, obj_r, grab_cost)
            if math.isfinite(c):
                # entering on the bias side: the line comes from +y when it heads -y (yaw < 0)
                side = -math.copysign(1.0, g.yaw) if abs(g.yaw) > 1e-6 else 0.0
                c += 1e-5 * (0.0 if side == bias else 1.0) + 1e-6 * abs(g.yaw)
                out.append(Line(g, c))
    out.sort(key=lambda ln: ln.cost)
    return out


def ranked_lines(priv, bias: int, grab_cost: float | None, exclude=()) -> list[Line]:
    """Straight insertions to the target of the privileged state ``priv`` (object kinds, xyz
    (n, 3) m and yaw (n,) rad, the target first), ranked by the clutter in their corridor
    (:func:`insertion_lines` with the seed's ``bias`` and ``grab_cost``; boxes also at lateral
    offsets of ±15 mm). Lines within 5° of a yaw in ``exclude`` (rad) are left out unless no
    other is left; with none clearing the walls (a displaced target), the head-on line."""
    xyz = np.asarray(priv["xyz"], dtype=np.float64)
    kinds = priv["kinds"]
    r = np.array([OBJECT_KINDS[k].radius for k in kinds[1:]])
    offs = (0.0,) if OBJECT_KINDS[kinds[0]].shape == "can" else (-0.015, 0.0, 0.015)
    lines = insertion_lines(kinds[0], xyz[0], float(priv["yaw"][0]), xyz[1:, :2], r,
                            bias, offsets=offs, grab_cost=grab_cost)
    out = [ln for ln in lines
           if all(abs(wrap(ln.grasp.yaw - y)) > math.radians(5.0) for y in exclude)]
    if not (out or lines):  # nothing clears the walls (a displaced target): head-on
        g = grasp_pose(kinds[0], xyz[0], float(priv["yaw"][0]), 0.0)
        return [Line(g, math.inf)]
    return out or lines
