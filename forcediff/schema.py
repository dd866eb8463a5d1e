"""The one definition of forcediff's data: keys, shapes, dtypes, units and frames.

Everything that produces or consumes observations and actions — the replay buffer, the
dataset, the policy, the simulator and the robot adapter — imports its names from here.

Units are SI throughout (m, N, N·m, s) except suction line pressure, in kPa gauge.

Frames
------
Cabinet frame
    Origin at the centre of the shelf opening on the shelf floor; +x into the cabinet,
    +y to the left (seen from the opening), +z up. Grid column 0 lies at the left wall
    (+y side), column 4 at the right wall; row 0 at the opening, row 6 at the back wall.
TCP frame
    At the suction cup on the end-effector's tip. x_tcp points out of the tip (into the
    cabinet at yaw 0), z_tcp up, y_tcp to the left. Roll and pitch stay level; operators
    and the expert command x, y, z and yaw. The home orientation is the identity.
Wrench sign
    ``wrench`` is the force and torque that the *environment exerts on the end-effector*,
    expressed in the TCP frame: pushing the tip into a wall ahead reads negative F_x.
Tactile sensor frames
    Two identical 7x7 skins, mirrored on the two side faces, each right-handed:
    z = outward normal of the face (a press reads negative z), x = along the
    end-effector pointing back toward the wrist, y = z × x, which points *up* on the
    left sensor and *down* on the right one. Taxel i of an array sits at row i // 7
    (0 = top edge) and column i % 7 (0 = nearest the tip).
Quaternions
    Stored x, y, z, w (scalar last). MuJoCo and Flexiv RDK are w-first: convert only
    with :func:`quat_wxyz_to_xyzw` / :func:`quat_xyzw_to_wxyz`. Canonical sign is the
    hemisphere of the home orientation (q · q_home ≥ 0), see :func:`canonicalize_quat`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

# --------------------------------------------------------------------------------------
# Rates and horizons (the paper's Diffusion Policy settings)
# --------------------------------------------------------------------------------------
CONTROL_HZ: float = 10.0
"""f_s: observation and action rate of the control loop, Hz."""
CONTROL_DT: float = 1.0 / CONTROL_HZ
"""Control period, s."""
EPISODE_TIMEOUT_S: float = 120.0
"""Task timeout, s (≈ 1,200 steps at 10 Hz)."""
MAX_EPISODE_STEPS: int = int(round(EPISODE_TIMEOUT_S * CONTROL_HZ))
N_OBS_STEPS: int = 2
"""Observation frames the policy conditions on."""
N_ACTION_STEPS: int = 8
"""n_act: actions executed per inference (the reaction window is n_act / f_s)."""
HORIZON: int = 16
"""Actions predicted per inference."""

# --------------------------------------------------------------------------------------
# Suction
# --------------------------------------------------------------------------------------
GRASP_PRESSURE_KPA: float = -6.9
"""Binary grasp signal = 1 when line pressure < this gauge pressure (kPa)."""

# --------------------------------------------------------------------------------------
# Tactile layout
# --------------------------------------------------------------------------------------
N_TACTILE_SENSORS: int = 2
"""[left, right] skins."""
TAXEL_ROWS: int = 7
TAXEL_COLS: int = 7
N_TAXELS: int = TAXEL_ROWS * TAXEL_COLS
"""49 taxels per array; taxel i at row i // 7 (0 = top), column i % 7 (0 = at the tip)."""
LEFT, RIGHT = 0, 1
"""Indices of the two sensors along the tactile array's first axis."""
AXIS_X, AXIS_Y, AXIS_Z = 0, 1, 2
"""Last-axis indices of a triaxial force: x shear, y shear, z normal."""


def taxel_row_col(i: int | np.ndarray) -> tuple:
    """Row (0 = top edge) and column (0 = nearest the tip) of taxel ``i`` in its 7x7 array."""
    return np.asarray(i) // TAXEL_COLS, np.asarray(i) % TAXEL_COLS


# --------------------------------------------------------------------------------------
# Observation and action keys
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Field:
    """One signal of the schema: its per-step shape, dtype, unit and frame."""

    shape: tuple[int, ...]
    dtype: np.dtype
    unit: str
    doc: str


CAMERA_SIZE: int = 128
OBS_FIELDS: dict[str, Field] = {
    "camera": Field((CAMERA_SIZE, CAMERA_SIZE, 3), np.dtype(np.uint8), "-",
                    "eye-in-hand RGB image, H x W x 3"),
    "tactile": Field((N_TACTILE_SENSORS, N_TAXELS, 3), np.dtype(np.float32), "N",
                     "[left, right] x taxel x (x shear, y shear, z normal), sensor frames, "
                     "compression negative"),
    "wrench": Field((6,), np.dtype(np.float32), "N, N·m",
                    "force (3) and torque (3) on the end-effector, TCP frame"),
    "tcp_pose": Field((7,), np.dtype(np.float32), "m, -",
                      "TCP position xyz in the cabinet frame + quaternion x, y, z, w"),
    "pressure": Field((1,), np.dtype(np.float32), "kPa", "suction line gauge pressure"),
}
OBS_KEYS: tuple[str, ...] = tuple(OBS_FIELDS)

MAX_SCENE_OBJECTS: int = 35
"""Rows of :data:`PERCEPTION_FIELDS` ``visible_objects``: one per cell of the shelf's 5 x 7 grid."""
VISIBLE_PIXELS, VISIBLE_POS, VISIBLE_YAW, VISIBLE_HALF_WIDTH, VISIBLE_BOX = 0, slice(1, 4), 4, 5, 6
"""Columns of a ``visible_objects`` row."""
PERCEPTION_FIELDS: dict[str, Field] = {
    "visible_objects": Field((MAX_SCENE_OBJECTS, 7), np.dtype(np.float32), "px, m, rad, m, -",
                             "per scene object (row 0 the target, then the obstacles, unused rows "
                             "0 px): the eye-in-hand image's pixels it covers (renderer "
                             "segmentation), and only while it covers at least one: its position "
                             "xyz (cabinet frame), yaw, half width and 1 for a box / 0 for a can "
                             "(NaN while it covers none)"),
}
"""Observation keys a demonstrator may read but no policy ever receives: a stand-in for a
person's perception of what the camera image shows. The rollout loop hands them only to an
agent that names them in ``perception_keys`` (asking the env to produce them); they are never
recorded in an episode or a replay buffer (``OBS_KEYS`` holds none of them)."""
PERCEPTION_KEYS: tuple[str, ...] = tuple(PERCEPTION_FIELDS)
LOWDIM_OBS_KEYS: tuple[str, ...] = ("tcp_pose", "wrench", "pressure")

ACTION_KEY: str = "action"
ACTION_DIM: int = 8
ACTION_FIELD = Field((ACTION_DIM,), np.dtype(np.float32), "m, -, -",
                     "[x, y, z, qx, qy, qz, qw, g]: commanded TCP pose + binary suction command")
ACTION_POS = slice(0, 3)
ACTION_QUAT = slice(3, 7)
ACTION_GRIPPER = 7
POSE_POS = slice(0, 3)
POSE_QUAT = slice(3, 7)

# --------------------------------------------------------------------------------------
# Possible values: a reading outside these is a sensor fault, never a measurement
# --------------------------------------------------------------------------------------
WRENCH_FORCE_RANGE_N: float = 200.0
"""|F| per axis of a possible wrench reading, N: no contact of this task comes near it (the
simulated drive saturates at 50 N per axis and the 26 N net threshold ends an episode long
before); a larger reading is a fault of the joint-torque estimate."""
WRENCH_TORQUE_RANGE_NM: float = 40.0
"""|τ| per axis of a possible wrench reading, N·m (the simulated yaw drive saturates at 8 N·m)."""
TACTILE_RANGE_N: float = 30.0
"""|f| per axis of a possible taxel reading, N: five times F_peak, and below the serial link's
±32.8 N full scale at the default calibration, so a saturated taxel reads as a fault."""
PRESSURE_RANGE_KPA: tuple[float, float] = (-101.325, 100.0)
"""Possible suction line gauge pressures, kPa: nothing is below vacuum (−101.325 kPa gauge),
and the line has no source of overpressure."""
TCP_POSITION_RANGE_M: float = 2.0
"""|x|, |y|, |z| of a possible TCP position in the cabinet frame, m (the arm reaches < 1 m)."""

QUAT_NORM_TOLERANCE: float = 1e-3
"""Largest |‖q‖ − 1| of a quaternion that counts as a unit quaternion: float32 rounding of a
unit quaternion is ~1e-7, so anything beyond 1e-3 was never normalised (or is not a
rotation, e.g. all zeros). A quaternion component's possible range is ±(1 + this)."""

VALUE_RANGES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "wrench": (-np.r_[[WRENCH_FORCE_RANGE_N] * 3, [WRENCH_TORQUE_RANGE_NM] * 3],
               np.r_[[WRENCH_FORCE_RANGE_N] * 3, [WRENCH_TORQUE_RANGE_NM] * 3]),
    "tactile": (np.full(3, -TACTILE_RANGE_N), np.full(3, TACTILE_RANGE_N)),
    "pressure": (np.array([PRESSURE_RANGE_KPA[0]]), np.array([PRESSURE_RANGE_KPA[1]])),
    "tcp_pose": (np.r_[[-TCP_POSITION_RANGE_M] * 3, [-1.0 - QUAT_NORM_TOLERANCE] * 4],
                 np.r_[[TCP_POSITION_RANGE_M] * 3, [1.0 + QUAT_NORM_TOLERANCE] * 4]),
}
"""key -> (low, high) per component of the last axis: the physically possible readings.
Camera bytes are always possible; actions are checked by the environments when executed, and
by :func:`episode_value_problem` when recorded."""
ACTION_RANGES: tuple[np.ndarray, np.ndarray] = (
    np.r_[[-TCP_POSITION_RANGE_M] * 3, [-1.0 - QUAT_NORM_TOLERANCE] * 4, [0.0]],
    np.r_[[TCP_POSITION_RANGE_M] * 3, [1.0 + QUAT_NORM_TOLERANCE] * 4, [1.0]])
"""(low, high) per component of a recordable action: a TCP position target within
:data:`TCP_POSITION_RANGE_M`, quaternion components, and the suction command in [0, 1]
(binary by convention; > 0.5 is on)."""
QUAT_SLICES: dict[str, slice] = {"tcp_pose": POSE_QUAT, ACTION_KEY: ACTION_QUAT}
"""key -> the slice of the last axis that holds the key's quaternion (x, y, z, w)."""
SENSOR_KEYS: tuple[str, ...] = ("wrench", "tactile", "pressure")
"""The measured signals whose readings the safety monitor checks every step."""


def value_problem(key: str, values) -> str | None:
    """Why ``values`` (..., *field shape) of ``key`` are not a possible reading, or None.

    Non-finite values and values outside :data:`VALUE_RANGES` are problems; the message names
    the key, the first offending component and its value (with the unit).
    """
    if key not in VALUE_RANGES:
        return None
    x = np.asarray(values, dtype=np.float64)
    lo, hi = VALUE_RANGES[key]
    bad = ~np.isfinite(x) | (x < lo) | (x > hi)
    if not bad.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    v, c = x[idx], idx[-1]
    where = f"'{key}'[{', '.join(map(str, idx))}]"
    if not np.isfinite(v):
        return f"{where} is {v} (non-finite)"
    return (f"{where} = {v:.6g} {ALL_FIELDS[key].unit} is outside the possible range "
            f"[{lo[c]:.6g}, {hi[c]:.6g}]")


def episode_value_problem(key: str, values) -> str | None:
    """Why ``values`` (T, *field shape) of ``key``, one episode as recorded, are not possible,
    or None: a component outside :data:`VALUE_RANGES` (:data:`ACTION_RANGES` for ``action``)
    or non-finite, or a quaternion whose norm is off 1 by more than
    :data:`QUAT_NORM_TOLERANCE`. The message names the key, the step, the component and the
    value. Camera bytes are always possible."""
    ranges = ACTION_RANGES if key == ACTION_KEY else VALUE_RANGES.get(key)
    if ranges is None:
        return None
    x = np.asarray(values, dtype=np.float64)
    lo, hi = ranges
    bad = ~np.isfinite(x) | (x < lo) | (x > hi)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        v, c = x[idx], idx[-1]
        where = f"'{key}' step {idx[0]}, component {', '.join(map(str, idx[1:]))}"
        if not np.isfinite(v):
            return f"{where} is {v} (non-finite)"
        units = ALL_FIELDS[key].unit.split(", ")  # per group of 3 components: "N, N·m"
        unit = units[min(c // 3, len(units) - 1)] if key != "tactile" else units[0]
        return (f"{where} = {v:.6g}{'' if unit == '-' else ' ' + unit} is outside the possible "
                f"range [{lo[c]:.6g}, {hi[c]:.6g}]")
    if key in QUAT_SLICES:
        norm = np.linalg.norm(x[..., QUAT_SLICES[key]], axis=-1)
        off = np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE
        if off.any():
            step = int(np.argwhere(off)[0][0])
            q = x[step, QUAT_SLICES[key]]
            return (f"'{key}' step {step}: quaternion (x, y, z, w) {np.round(q, 6).tolist()} has "
                    f"norm {norm[step]:.6g}, not 1 ± {QUAT_NORM_TOLERANCE:g} (normalise it, or "
                    f"convert from w-first with quat_wxyz_to_xyzw)")
    return None


def check_values(arrays: Mapping[str, np.ndarray], keys=None, context: str = "") -> None:
    """Raise :class:`SchemaError` naming the first key of ``keys`` (default: every key with a
    range that ``arrays`` holds) whose values are non-finite or impossible; the message is
    :func:`value_problem`'s, after ``context`` (e.g. ``"predict_action: visible input "``)."""
    for k in (keys if keys is not None else [k for k in VALUE_RANGES if k in arrays]):
        problem = value_problem(k, arrays[k])
        if problem:
            raise SchemaError(context + problem)


def suction_command(g) -> bool:
    """The suction valve state an action's gripper value ``g`` commands (g > 0.5 = on).

    Raises:
        ValueError: ``g`` is NaN or inf (``NaN > 0.5`` is false and would switch the valve off
            silently; ``bool(NaN)`` is true and would switch it on).
    """
    v = float(g)
    if not math.isfinite(v):
        raise ValueError(f"suction command (action[{ACTION_GRIPPER}]) is {v}; refused (must be finite)")
    return v > 0.5


ALL_FIELDS: dict[str, Field] = {**OBS_FIELDS, ACTION_KEY: ACTION_FIELD}
"""Every array a replay buffer episode holds, per time step."""

FLOAT_KEYS: tuple[str, ...] = tuple(k for k, f in ALL_FIELDS.items() if f.dtype.kind == "f")


class SchemaError(ValueError):
    """An array does not match the schema; the message names the key at fault."""


def validate_step_arrays(arrays: Mapping[str, np.ndarray], keys=None, leading: int = 1,
                         check_finite: bool = True) -> int:
    """Check arrays with ``leading`` leading (time/batch) axes against the schema.

    Args:
        arrays: key -> array of shape (*lead, *Field.shape).
        keys: keys required (default: all of :data:`ALL_FIELDS`).
        leading: number of leading axes; all keys must agree on their sizes.
        check_finite: reject NaN/inf in float signals.

    Returns:
        The size of the first leading axis.

    Raises:
        SchemaError: naming the missing key, wrong dtype or shape, length mismatch or
        non-finite values.
    """
    keys = tuple(ALL_FIELDS) if keys is None else tuple(keys)
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise SchemaError(f"missing key(s) {missing}; expected {list(keys)}")
    lead_shape = None
    for k in keys:
        field = ALL_FIELDS[k]
        a = np.asarray(arrays[k])
        if a.dtype != field.dtype:
            raise SchemaError(f"key '{k}': dtype {a.dtype}, schema wants {field.dtype}")
        if a.ndim != leading + len(field.shape) or tuple(a.shape[leading:]) != field.shape:
            raise SchemaError(
                f"key '{k}': shape {tuple(a.shape)}, schema wants (*{leading} leading axes, "
                f"{', '.join(map(str, field.shape))})")
        if lead_shape is None:
            lead_shape = a.shape[:leading]
        elif a.shape[:leading] != lead_shape:
            raise SchemaError(f"key '{k}': leading shape {a.shape[:leading]} differs from "
                              f"{lead_shape} of the other keys (length mismatch)")
        if check_finite and field.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise SchemaError(f"key '{k}': contains NaN or inf")
    return int(lead_shape[0]) if lead_shape else 0


def _dtype_kind(x) -> str:
    """numpy's dtype kind ('u', 'i', 'f', 'b', ...) of a numpy array or a torch tensor."""
    if hasattr(x, "is_floating_point"):   # a torch tensor, without importing torch here
        if x.is_floating_point():
            return "f"
        return "u" if str(x.dtype) == "torch.uint8" else ("b" if str(x.dtype) == "torch.bool" else "i")
    return np.asarray(x).dtype.kind


def validate_obs_batch(obs, n_obs_steps: int, array_type: type | None = None) -> int:
    """Check a batch of observation histories, each key (B, n_obs_steps, *Field.shape), and
    return B. Image keys must be uint8, signals any float dtype (values are not checked here;
    see :data:`VALUE_RANGES`).

    Args:
        obs: key -> array or tensor for every key of :data:`OBS_KEYS`.
        n_obs_steps: the second (history) axis' size.
        array_type: when given, the type every value must be (e.g. ``torch.Tensor``).

    Raises:
        SchemaError: naming the missing key, wrong type, shape, dtype or batch size.
    """
    if not hasattr(obs, "keys"):
        raise SchemaError(f"observations must be a dict of tensors, got {type(obs).__name__}")
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise SchemaError(f"missing observation key(s) {missing}; expected {list(OBS_KEYS)}")
    batch = None
    for k in OBS_KEYS:
        x, field = obs[k], OBS_FIELDS[k]
        if array_type is not None and not isinstance(x, array_type):
            raise SchemaError(f"key '{k}': expected a {array_type.__module__}.{array_type.__name__}, "
                              f"got {type(x).__name__}")
        want = ("B", n_obs_steps, *field.shape)
        if x.ndim != len(want) or x.shape[1] != n_obs_steps or tuple(x.shape[2:]) != field.shape:
            raise SchemaError(f"key '{k}': shape {tuple(x.shape)}, expected {want}")
        kind = _dtype_kind(x)
        if field.dtype.kind == "u" and kind != "u":
            raise SchemaError(f"key '{k}': dtype {x.dtype}, expected uint8")
        if field.dtype.kind == "f" and kind != "f":
            raise SchemaError(f"key '{k}': dtype {x.dtype}, expected a float dtype ({field.unit})")
        if batch is None:
            batch = x.shape[0]
        elif x.shape[0] != batch:
            raise SchemaError(f"key '{k}': batch size {x.shape[0]} differs from {batch} of the other keys")
    return int(batch)


# --------------------------------------------------------------------------------------
# Quaternion helpers (x, y, z, w everywhere in forcediff)
# --------------------------------------------------------------------------------------
HOME_QUAT_XYZW = np.array([0.0, 0.0, 0.0, 1.0])
"""Home orientation (identity), defines the canonical quaternion hemisphere."""


def quat_wxyz_to_xyzw(q):
    """w-first (MuJoCo, Flexiv RDK) -> schema x, y, z, w. Works on (..., 4) numpy arrays."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_xyzw_to_wxyz(q):
    """Schema x, y, z, w -> w-first (MuJoCo, Flexiv RDK). Works on (..., 4) numpy arrays."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def canonicalize_quat(q):
    """Flip (..., 4) x,y,z,w quaternions into the home hemisphere (q · q_home ≥ 0).

    Works for numpy arrays and torch tensors alike.
    """
    home = HOME_QUAT_XYZW
    if hasattr(q, "new_tensor"):  # torch
        h = q.new_tensor(home)
        dot = (q * h).sum(-1, keepdim=True)
        return q * (1.0 - 2.0 * (dot < 0).to(q.dtype))
    q = np.asarray(q)
    dot = (q * home).sum(-1, keepdims=True)
    return np.where(dot < 0, -q, q)


def yaw_to_quat(yaw):
    """Level orientation with yaw ``yaw`` (rad, about +z) as x, y, z, w; (...,) -> (..., 4)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def quat_to_yaw(q):
    """Yaw (rad) of (..., 4) x, y, z, w quaternions (exact for level orientations)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def make_action(pos, yaw, suction: bool) -> np.ndarray:
    """Build an 8-d action from a TCP position (m, cabinet frame), yaw (rad) and suction."""
    a = np.zeros(ACTION_DIM, dtype=np.float32)
    a[ACTION_POS] = pos
    a[ACTION_QUAT] = canonicalize_quat(yaw_to_quat(yaw))
    a[ACTION_GRIPPER] = 1.0 if suction else 0.0
    return a


def binary_pressure(pressure_kpa):
    """Binary grasp signal: 1.0 where line pressure < :data:`GRASP_PRESSURE_KPA` (numpy or torch)."""
    if hasattr(pressure_kpa, "new_tensor"):
        return (pressure_kpa < GRASP_PRESSURE_KPA).to(pressure_kpa.dtype)
    return (np.asarray(pressure_kpa) < GRASP_PRESSURE_KPA).astype(np.float32)
