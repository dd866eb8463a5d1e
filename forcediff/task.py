"""Task definition shared by the simulator and the real robot: scene seed ranges, home pose,
goal region and the success test live here (docs/conventions.md).

Training scenes and evaluation scenes come from disjoint seed ranges, defined only here.
"""

from __future__ import annotations

TRAIN_SEED_START: int = 0
"""Demonstration scenes use seeds TRAIN_SEED_START, TRAIN_SEED_START + 1, ..."""
EVAL_SEED_START: int = 1_000_000
"""Evaluation scenes use seeds EVAL_SEED_START, EVAL_SEED_START + 1, ... (never trained on)."""
SEED_RANGE_SIZE: int = 1_000_000


def train_seed(i: int) -> int:
    """The i-th training scene seed."""
    if not 0 <= i < SEED_RANGE_SIZE:
        raise ValueError(f"training scene index {i} out of range [0, {SEED_RANGE_SIZE})")
    return TRAIN_SEED_START + i


def eval_seed(i: int) -> int:
    """The i-th evaluation scene seed (disjoint from every training seed)."""
    if not 0 <= i < SEED_RANGE_SIZE:
        raise ValueError(f"evaluation scene index {i} out of range [0, {SEED_RANGE_SIZE})")
    return EVAL_SEED_START + i


def is_eval_seed(seed: int) -> bool:
    return EVAL_SEED_START <= seed < EVAL_SEED_START + SEED_RANGE_SIZE


# --------------------------------------------------------------------------------------
# Home pose, goal region, tolerances and the success test (shared by sim and robot)
# --------------------------------------------------------------------------------------
import numpy as _np  # noqa: E402

HOME_POSE: _np.ndarray = _np.array([-0.12, 0.0, 0.06, 0.0, 0.0, 0.0, 1.0])
"""Home TCP pose in the cabinet frame: xyz (m) + quaternion x, y, z, w. 12 cm in front of
the opening, centred, 6 cm above the shelf-floor level (the end-effector's mid-height)."""
HOME_POS_TOL: float = 0.03
"""A TCP within this distance (m) of HOME_POSE's position counts as "at home"."""
HOME_YAW_TOL: float = 0.35
"""... and within this yaw (rad, ≈ 20°) of HOME_POSE's orientation."""
GOAL_CENTER: _np.ndarray = _np.array([-0.10, 0.0])
"""Centre (x, y) of the goal region, m: a marked square on the floor beneath home, in front
of the opening (the floor in front of the shelf is at the shelf-floor level, z = 0)."""
GOAL_HALF_SIZE: _np.ndarray = _np.array([0.07, 0.09])
"""Half sizes (x, y) of the goal region, m (x from −0.17 to −0.03, y from −0.09 to 0.09)."""
REST_SPEED: float = 0.02
"""An object moving slower than this (m/s) counts as resting."""
SETTLE_TIME: float = 1.5
"""After release, the target must come to rest in the goal region within this time (s)."""


def home_distance(tcp_pose) -> float:
    """Distance (m) from a TCP pose's position (the first 3 of (7,)) to HOME_POSE's."""
    return float(_np.linalg.norm(_np.asarray(tcp_pose, dtype=_np.float64)[0:3] - HOME_POSE[0:3]))


def at_home(tcp_pose) -> bool:
    """Whether a TCP pose (7,) (xyz + quat xyzw) is at HOME_POSE within the tolerances."""
    from forcediff.schema import quat_to_yaw

    p = _np.asarray(tcp_pose, dtype=_np.float64)
    if home_distance(p) > HOME_POS_TOL:
        return False
    dyaw = quat_to_yaw(p[3:7]) - quat_to_yaw(HOME_POSE[3:7])
    dyaw = (dyaw + _np.pi) % (2 * _np.pi) - _np.pi
    return bool(abs(dyaw) <= HOME_YAW_TOL)


def in_goal_region(xy) -> bool:
    """Whether a floor point (x, y) (m, cabinet frame) lies inside the goal region."""
    d = _np.abs(_np.asarray(xy, dtype=_np.float64)[0:2] - GOAL_CENTER)
    return bool(_np.all(d <= GOAL_HALF_SIZE))


def success_test(released_at_home: bool, target_xy, target_speed: float, target_held: bool) -> bool:
    """The task's success test, evaluated after a release.

    Args:
        released_at_home: the target was held by suction and released with the TCP at home
            (:func:`at_home`).
        target_xy: target centre (x, y), m, cabinet frame.
        target_speed: target linear speed, m/s.
        target_held: whether suction still holds the target.

    Returns:
        True when the released target rests (speed < REST_SPEED) inside the goal region.
        The success time is the moment of release (the caller records it).
    """
    return bool(released_at_home and not target_held and target_speed < REST_SPEED
                and in_goal_region(target_xy))


DEFAULT_ENV: dict = {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True}
"""The simulated task as a Hydra-style spec (built in each worker process): the environment of
collection, evaluation and training-time evaluation when none is given."""
