"""Eye-in-hand frames from random training scenes, with labels from the simulator.

For each scene (a *training* seed, :func:`forcediff.task.train_seed`; evaluation seeds are
refused) the TCP is placed at poses spread over where the arm goes (:func:`insertion_poses`):
along straight insertion paths from the opening toward the target, at a random depth along
the path, a random lateral offset from it and a random yaw about the heading. Objects the
end-effector would overlap at that pose are taken out of the scene for that frame (the arm
has pushed them aside), the eye-in-hand camera renders (128 x 128, as the policy sees it) and
the labels are read from the model:

====================  ====  ==========================================================
label                 unit  meaning
====================  ====  ==========================================================
``visible``           0/1   at least :data:`MIN_VISIBLE_PX` pixels of the target in the frame
``target_xy``         m     target centre relative to the TCP, TCP horizontal frame (x ahead, y left)
``target_yaw``        rad   box targets: the box's yaw relative to the TCP, modulo 90° (a square
                            box looks the same every quarter turn), in [-45°, 45°); NaN for cans
``corridor``          m     free distance ahead: to the first obstacle centre within the
                            end-effector's lane (its half thickness plus the object's radius),
                            capped at :data:`LABEL_CAP`
``nearest``           m     distance from the TCP to the nearest obstacle's surface (centre
                            distance minus radius), capped at :data:`LABEL_CAP`
====================  ====  ==========================================================
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from forcediff.sim import gl
from forcediff.sim.env import WORKSPACE_HIGH, WORKSPACE_LOW, CabinetEnv
from forcediff.sim.mjcf import EE_THICKNESS
from forcediff.sim.objects import OBJECT_KINDS
from forcediff.task import is_eval_seed

MIN_VISIBLE_PX = 20
"""Target pixels (of 128 x 128) for the frame to count as showing the target."""
LABEL_CAP = 0.30
"""m: corridor and nearest-obstacle labels saturate here."""
LATERAL_SIGMA = 0.04
"""m: standard deviation of a pose's lateral offset from its insertion path."""
YAW_RANGE = math.radians(35.0)
"""rad: a pose's yaw is the path's heading plus a uniform draw in +-YAW_RANGE."""
DEPTH_RANGE = (-0.06, 0.06)
"""m: a path ends this far before (negative) or past the target's centre."""
HEIGHT_RANGE = (0.045, 0.075)
"""m: TCP height (the expert's insertion height is HOME_POSE's, 6 cm)."""


def check_training_seed(seed: int) -> int:
    """``seed`` if it is not an evaluation seed, else ValueError (frames train encoders)."""
    if is_eval_seed(int(seed)):
        raise ValueError(f"scene seed {seed} is an evaluation seed (forcediff.task.eval_seed); encoders "
                         "pre-train on training seeds only")
    return int(seed)


def insertion_poses(rng: np.random.Generator, target_xy, n: int) -> np.ndarray:
    """(n, 4) TCP poses (x, y, z m, yaw rad): for each, a path from a random point of the
    opening (x in [-0.04, 0.02] m, y across the shelf) to the target's (x, y) plus a depth
    offset (:data:`DEPTH_RANGE`); a point a uniform fraction along it, offset sideways by
    N(0, :data:`LATERAL_SIGMA`); yaw = the path's heading + U(+-:data:`YAW_RANGE`); clipped to
    the env's workspace."""
    tx, ty = float(target_xy[0]), float(target_xy[1])
    out = np.empty((int(n), 4))
    for i in range(int(n)):
        start = np.array([rng.uniform(-0.04, 0.02), rng.uniform(WORKSPACE_LOW[1], WORKSPACE_HIGH[1]) * 0.8])
        end = np.array([tx + rng.uniform(*DEPTH_RANGE), ty])
        d = end - start
        heading = math.atan2(d[1], d[0])
        p = start + rng.uniform(0.0, 1.0) * d
        p += rng.normal(0.0, LATERAL_SIGMA) * np.array([-math.sin(heading), math.cos(heading)])
        yaw = heading + rng.uniform(-YAW_RANGE, YAW_RANGE)
        out[i] = [p[0], p[1], rng.uniform(*HEIGHT_RANGE), yaw]
    return np.clip(out, WORKSPACE_LOW, WORKSPACE_HIGH)


def recorded_poses(buffer_path) -> np.ndarray:
    """(N, 4) TCP poses (x, y, z, yaw) of every step of a replay buffer's ``tcp_pose``."""
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.schema import quat_to_yaw

    buf = ReplayBuffer.open(buffer_path, mode="r")
    try:
        pose = np.asarray(buf.zarr_array("tcp_pose")[:], np.float64)
    finally:
        buf.close()
    return np.concatenate([pose[:, :3], quat_to_yaw(pose[:, 3:7])[:, None]], axis=1)


def scene_geoms(env: CabinetEnv) -> tuple[set[int], dict[int, int]]:
    """(the end-effector's geom ids, geom id -> object index) of the env's current model."""
    m = env.model
    ee = set(np.flatnonzero(m.geom_bodyid == env.ee_body).tolist())
    return ee, {int(g): i for i, b in enumerate(env.obj_body) for g in np.flatnonzero(m.geom_bodyid == b)}


def clear_overlaps(env: CabinetEnv, ee_geoms: set[int], geom_obj: dict[int, int], keep: int | None = None
                   ) -> list[int]:
    """Move every object (but ``keep``) the end-effector penetrates at its current pose far below
    the floor (the arm has pushed it aside); returns their indices."""
    m, d = env.model, env.data
    removed: list[int] = []
    for _ in range(4):
        mujoco.mj_forward(m, d)
        hit = set()
        for c in d.contact[:d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if c.dist < 0 and (g1 in ee_geoms) != (g2 in ee_geoms):
                other = g2 if g1 in ee_geoms else g1
                if other in geom_obj and geom_obj[other] != keep:
                    hit.add(geom_obj[other])
        if not hit:
            break
        for i in hit:
            d.qpos[env.obj_qadr[i] + 2] = -5.0 - i   # out of sight, out of contact
        removed += sorted(hit)
    return removed


class FrameRenderer:
    """Renders labelled eye-in-hand frames of one scene after another (one env, reused)."""

    def __init__(self, n_obstacles=None, env_kwargs: dict | None = None):
        kw = dict(env_kwargs or {})
        kw.update(sensor_noise=False, n_obstacles=n_obstacles)
        self.env = CabinetEnv(**kw)
        self._seg = None

    def close(self) -> None:
        if self._seg is not None:
            self._seg.close()
        self.env.close()

    def scene(self, seed: int, poses_per_scene: int, rng: np.random.Generator,
              recorded: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
        """(frames (P, 128, 128, 3) uint8, labels: key -> (P, ...)) of scene ``seed``; with
        ``recorded`` (M, 4) TCP poses (x, y, z, yaw) of demonstrations, half the poses are
        drawn from them (each moved by N(0, 1 cm) sideways and +-10° of yaw), half generated."""
        env = self.env
        env.reset(seed=check_training_seed(seed))
        if self._seg is not None:
            self._seg.close()
        self._seg = gl.make_renderer(env.model, 128, 128)
        self._seg.enable_segmentation_rendering()
        m, d = env.model, env.data
        self._target_geoms = np.flatnonzero(m.geom_bodyid == env.obj_body[0])
        self._ee_geoms, self._geom_obj = scene_geoms(env)
        qpos0 = d.qpos.copy()
        target_xy = d.xpos[env.obj_body[0], :2].copy()
        poses = insertion_poses(rng, target_xy, poses_per_scene)
        if recorded is not None and len(recorded):
            k = poses_per_scene // 2
            pick = recorded[rng.integers(0, len(recorded), k)].copy()
            pick[:, :2] += rng.normal(0.0, 0.01, (k, 2))
            pick[:, 3] += rng.uniform(-math.radians(10), math.radians(10), k)
            poses[:k] = np.clip(pick, WORKSPACE_LOW, WORKSPACE_HIGH)
        frames, labels = [], []
        for pose in poses:
            d.qpos[:] = qpos0
            frame, lab = self._frame(pose)
            frames.append(frame)
            labels.append(lab)
        d.qpos[:] = qpos0
        mujoco.mj_forward(m, d)
        return np.stack(frames), {k: np.array([lab[k] for lab in labels]) for k in labels[0]}

    def _clear_overlaps(self) -> list[int]:
        return clear_overlaps(self.env, self._ee_geoms, self._geom_obj)

    def _frame(self, pose: np.ndarray) -> tuple[np.ndarray, dict]:
        env, m, d = self.env, self.env.model, self.env.data
        d.qpos[env.ee_qadr] = pose
        removed = self._clear_overlaps()
        mujoco.mj_forward(m, d)
        rgb = env._camera()
        self._seg.update_scene(d, camera="eye_in_hand")
        seg = self._seg.render()
        visible = np.isin(seg[..., 0], self._target_geoms) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
        return rgb, self._labels(pose, int(visible.sum()), set(removed))

    def _labels(self, pose: np.ndarray, target_px: int, removed: set) -> dict:
        env, d = self.env, self.env.data
        x, y, _, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        rel = (d.xpos[env.obj_body, :2] - np.array([x, y])) @ np.array([[c, -s], [s, c]])   # (n, 2) TCP frame
        kinds = [OBJECT_KINDS[k] for k in env.obj_kinds]
        radius = np.array([k.radius for k in kinds])
        target = kinds[0]
        yaw_rel = np.nan
        if target.shape == "box":
            q = d.xquat[env.obj_body[0]]
            t_yaw = 2.0 * math.atan2(q[3], q[0])
            yaw_rel = (t_yaw - yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        obst = [i for i in range(1, len(kinds)) if i not in removed]
        lane = [i for i in obst if rel[i, 0] > 0 and abs(rel[i, 1]) < EE_THICKNESS / 2 + radius[i]]
        corridor = min([rel[i, 0] for i in lane], default=LABEL_CAP)
        nearest = min([float(np.hypot(*rel[i])) - radius[i] for i in obst], default=LABEL_CAP)
        return {"visible": target_px >= MIN_VISIBLE_PX, "target_px": target_px, "target_xy": rel[0],
                "target_yaw": yaw_rel, "corridor": min(corridor, LABEL_CAP),
                "nearest": float(np.clip(nearest, 0.0, LABEL_CAP)), "pose": pose}


