"""Which scene objects the eye-in-hand camera sees, and their poses while seen: the
``visible_objects`` perception key (:data:`forcediff.schema.PERCEPTION_FIELDS`).

A stand-in for a person's perception of the image: the renderer's segmentation of the same
eye-in-hand view the policy receives says which objects cover its pixels and how many, and an
object's pose is given only while it covers at least one. Nothing else of the simulator's
state leaves through it. Produced by :meth:`forcediff.sim.env.CabinetEnv.enable_perception`.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from forcediff.schema import (
    CAMERA_SIZE,
    MAX_SCENE_OBJECTS,
    PERCEPTION_FIELDS,
    PERCEPTION_KEYS,
    VISIBLE_BOX,
    VISIBLE_HALF_WIDTH,
    VISIBLE_PIXELS,
    VISIBLE_POS,
    VISIBLE_YAW,
)
from forcediff.sim import gl

VISIBLE_OBJECTS_SHAPE: tuple[int, int] = PERCEPTION_FIELDS["visible_objects"].shape


def object_pixels(segmentation: np.ndarray, geom_object: np.ndarray) -> np.ndarray:
    """Pixels each object covers in a segmentation image.

    Args:
        segmentation: (H, W, 2) int, MuJoCo's segmentation render: per pixel the object id and
            its ``mjtObj`` type (-1 where nothing is drawn).
        geom_object: (n_geoms,) int, the scene-object index of each geom, -1 for geoms of no
            object (walls, floor, the end-effector).

    Returns:
        (MAX_SCENE_OBJECTS,) int64 pixel counts, object index order.
    """
    seg = np.asarray(segmentation)
    ids = seg[..., 0].reshape(-1)
    is_geom = seg[..., 1].reshape(-1) == int(mujoco.mjtObj.mjOBJ_GEOM)
    is_geom &= (ids >= 0) & (ids < len(geom_object))
    obj = geom_object[ids[is_geom]]
    obj = obj[obj >= 0]
    return np.bincount(obj, minlength=MAX_SCENE_OBJECTS)[:MAX_SCENE_OBJECTS]


def visible_objects_table(pixels: np.ndarray, xyz: np.ndarray, yaw: np.ndarray,
                          half_width: np.ndarray, is_box: np.ndarray) -> np.ndarray:
    """The ``visible_objects`` array (MAX_SCENE_OBJECTS, 7) float32: pixel counts (n,) of the
    scene's n objects, and their positions (n, 3) m, yaws (n,) rad, half widths (n,) m and
    shapes (n,) bool, kept only for objects covering at least one pixel (NaN elsewhere)."""
    n = len(xyz)
    if n > MAX_SCENE_OBJECTS:
        raise ValueError(f"a scene of {n} objects exceeds MAX_SCENE_OBJECTS = {MAX_SCENE_OBJECTS}")
    out = np.full(VISIBLE_OBJECTS_SHAPE, np.nan, np.float32)
    out[:, VISIBLE_PIXELS] = 0.0
    out[:n, VISIBLE_PIXELS] = pixels[:n]
    seen = np.flatnonzero(np.asarray(pixels[:n]) > 0)
    out[seen, VISIBLE_POS] = np.asarray(xyz)[seen]
    out[seen, VISIBLE_YAW] = np.asarray(yaw)[seen]
    out[seen, VISIBLE_HALF_WIDTH] = np.asarray(half_width)[seen]
    out[seen, VISIBLE_BOX] = np.asarray(is_box, dtype=np.float32)[seen]
    return out


class VisibleObjects:
    """Renders the eye-in-hand segmentation of a :class:`~forcediff.sim.env.CabinetEnv` and
    returns its ``visible_objects`` array; its own renderer, rebuilt when the env's model is."""

    def __init__(self):
        self._renderer = None
        self._model = None
        self._geom_object: np.ndarray | None = None

    def _prepare(self, env) -> None:
        self.close()
        m = env.model
        self._renderer = gl.make_renderer(m, CAMERA_SIZE, CAMERA_SIZE)
        self._renderer.enable_segmentation_rendering()
        body_object = np.full(m.nbody, -1, np.int64)
        body_object[env.obj_body] = np.arange(len(env.obj_body))
        self._geom_object = body_object[m.geom_bodyid]
        self._model = m

    def __call__(self, env) -> np.ndarray:
        """``visible_objects`` (MAX_SCENE_OBJECTS, 7) of ``env``'s current state."""
        if self._model is not env.model:
            self._prepare(env)
        self._renderer.update_scene(env.data, camera="eye_in_hand")
        pixels = object_pixels(self._renderer.render(), self._geom_object)
        d = env.data
        quat = d.xquat[env.obj_body]                      # (n, 4) wxyz, upright objects
        yaw = np.array([(2.0 * math.atan2(q[3], q[0]) + math.pi) % (2 * math.pi) - math.pi for q in quat])
        specs = [p.spec for p in env.scene.objects]
        return visible_objects_table(pixels, d.xpos[env.obj_body], yaw,
                                     np.array([s.radius for s in specs]),
                                     np.array([s.shape == "box" for s in specs]))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer, self._model = None, None


def perception_for(env, keys, current: VisibleObjects | None) -> VisibleObjects | None:
    """The :class:`VisibleObjects` renderer ``env`` needs for the perception ``keys`` (the one
    it has, ``current``, or a new one; None for no keys and none yet).

    Raises:
        ValueError: a key not in :data:`forcediff.schema.PERCEPTION_KEYS`, or perception keys
            asked of an env without the plain eye-in-hand camera.
    """
    unknown = [k for k in keys if k not in PERCEPTION_KEYS]
    if unknown:
        raise ValueError(f"unknown perception key(s) {unknown}; CabinetEnv offers "
                         f"{list(PERCEPTION_KEYS)}")
    if keys and (env.fisheye or not env.camera_enabled):
        raise ValueError("perception keys need the plain eye-in-hand camera (camera=True, "
                         "fisheye=False)")
    if keys and current is None:
        return VisibleObjects()
    return current
