"""Frames between the Flexiv RDK and forcediff's schema, in one place.

The RDK reports and commands the pose of *its* TCP (configured in Flexiv Elements) in the
robot's *base* ("world") frame as ``[x, y, z, qw, qx, qy, qz]``, and the external wrench
"applied on TCP" in that TCP's axes. forcediff's schema wants the pose of *its* TCP
(docs/conventions.md: at the suction cup, x out of the tip, y left, z up) in the *cabinet* frame as
``[x, y, z, qx, qy, qz, qw]``, and the wrench the environment exerts on the end-effector in
its TCP axes. Two rigid transforms connect them:

``T_base_cabinet``
    The cabinet frame in the robot base frame (config; measured with
    :func:`cabinet_from_three_points`).
``T_rdktcp_tcp``
    forcediff's TCP frame in the RDK TCP frame (fixed by the tool; config). The default
    assumes the Elements TCP sits at the cup centre with its z axis along the tool's
    approach direction (Flexiv's convention) and its x axis pointing down when the tool is
    level: then x_tcp = z_rdk, y_tcp = y_rdk, z_tcp = -x_rdk.

So ``T_cabinet_tcp = inv(T_base_cabinet) @ T_base_rdktcp @ T_rdktcp_tcp`` and the inverse
for commands. Quaternion order is converted only here, with
:func:`forcediff.schema.quat_wxyz_to_xyzw` / :func:`forcediff.schema.quat_xyzw_to_wxyz`.

Wrench sign: the RDK's ``ext_wrench_in_tcp`` is the estimated external wrench applied on the
TCP (sensed, i.e. by the environment on the robot), matching forcediff's convention up to
``rdk_wrench_sign`` (+1; verify on a new installation by pushing the tip backwards by hand:
F_x must read negative).

Three-point calibration of the cabinet frame (:func:`cabinet_from_three_points`): jog the
arm (hand-guiding or the SpaceMouse) and touch with the suction-cup centre, reading the RDK
``tcp_pose`` position each time (``python -m forcediff.hardware.frames calibrate ...`` does
the arithmetic):

1. P_left: the front-left corner of the shelf floor (at the opening, against the left wall);
2. P_right: the front-right corner of the shelf floor;
3. P_back: any point on the floor along the left wall, well inside (e.g. the back-left corner).

The origin is the midpoint of P_left and P_right (the centre of the opening on the floor),
+y points from P_right to P_left, +x is the component of P_back - P_left orthogonal to y
(into the cabinet), +z = x × y (up). Because the TCP touched the points, the positions must
be those of forcediff's TCP origin (the cup), i.e. RDK TCP positions corrected by
``T_rdktcp_tcp``'s translation (``RdkPose @ T_rdktcp_tcp``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forcediff.schema import canonicalize_quat, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz

# --------------------------------------------------------------------------------------
# Rotation helpers (quaternions x, y, z, w)
# --------------------------------------------------------------------------------------


def quat_to_matrix(q_xyzw) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> (3, 3) rotation matrix (normalised first)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q} has zero or non-finite norm")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(R) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (x, y, z, w), home hemisphere (w ≥ 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    return canonicalize_quat(q / np.linalg.norm(q))


def make_transform(R=None, t=None) -> np.ndarray:
    """(4, 4) homogeneous transform from a rotation (3, 3) and translation (3,) m."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def invert(T) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def pose_xyzw_to_matrix(pose) -> np.ndarray:
    """Schema pose (7,) xyz + quat xyzw -> (4, 4)."""
    p = np.asarray(pose, dtype=np.float64)
    return make_transform(quat_to_matrix(p[3:7]), p[0:3])


def matrix_to_pose_xyzw(T) -> np.ndarray:
    """(4, 4) -> schema pose (7,) float64, quaternion in the home hemisphere."""
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def rdk_pose_to_matrix(pose_rdk) -> np.ndarray:
    """RDK pose [x, y, z, qw, qx, qy, qz] -> (4, 4). The only w-first reader."""
    p = np.asarray(pose_rdk, dtype=np.float64)
    if p.shape != (7,):
        raise ValueError(f"RDK pose must have 7 values [x, y, z, qw, qx, qy, qz], got shape {p.shape}")
    return make_transform(quat_to_matrix(quat_wxyz_to_xyzw(p[3:7])), p[0:3])


def matrix_to_rdk_pose(T) -> list[float]:
    """(4, 4) -> RDK pose [x, y, z, qw, qx, qy, qz] (list of floats). The only w-first writer."""
    q = quat_xyzw_to_wxyz(matrix_to_quat(T[:3, :3]))
    return [float(v) for v in np.concatenate([T[:3, 3], q])]


DEFAULT_R_RDKTCP_TCP = np.array([[0.0, 0.0, -1.0],
                                 [0.0, 1.0, 0.0],
                                 [1.0, 0.0, 0.0]])
"""Columns: forcediff's TCP x, y, z axes in the RDK TCP frame (x_tcp = z_rdk, z_tcp = -x_rdk)."""


# --------------------------------------------------------------------------------------
# The frames of one installation
# --------------------------------------------------------------------------------------
@dataclass
class RdkFrames:
    """Mapping between RDK base/TCP quantities and schema cabinet/TCP quantities.

    Args:
        T_base_cabinet: (4, 4) cabinet frame in the robot base frame.
        T_rdktcp_tcp: (4, 4) forcediff TCP in the RDK TCP frame.
        rdk_wrench_sign: +1 if the RDK wrench is the environment's wrench on the robot.
    """

    T_base_cabinet: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_rdktcp_tcp: np.ndarray = field(default_factory=lambda: make_transform(DEFAULT_R_RDKTCP_TCP))
    rdk_wrench_sign: float = 1.0

    def __post_init__(self):
        for name in ("T_base_cabinet", "T_rdktcp_tcp"):
            T = np.asarray(getattr(self, name), dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"{name} must be a 4x4 transform, got shape {T.shape}")
            R = T[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.999:
                raise ValueError(f"{name} has a rotation part that is not a proper rotation:\n{R}")
            setattr(self, name, T)
        if self.rdk_wrench_sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"rdk_wrench_sign must be +1 or -1, got {self.rdk_wrench_sign}")

    # ------------------------------------------------------------ poses
    def rdk_to_schema_pose(self, pose_rdk) -> np.ndarray:
        """RDK tcp_pose (7,) w-first, base frame -> schema tcp_pose (7,) float32, cabinet frame."""
        T = invert(self.T_base_cabinet) @ rdk_pose_to_matrix(pose_rdk) @ self.T_rdktcp_tcp
        return matrix_to_pose_xyzw(T).astype(np.float32)

    def schema_to_rdk_pose(self, pose_xyzw) -> list[float]:
        """Schema TCP pose target (7,) cabinet frame -> RDK pose command (7,) w-first, base frame."""
        T = self.T_base_cabinet @ pose_xyzw_to_matrix(pose_xyzw) @ invert(self.T_rdktcp_tcp)
        return matrix_to_rdk_pose(T)

    # ------------------------------------------------------------ wrench
    def rdk_to_schema_wrench(self, wrench_rdk) -> np.ndarray:
        """RDK ext_wrench_in_tcp (6,) -> schema wrench (6,) float32 in forcediff's TCP frame.

        Force and moment are rotated into the TCP axes; the moment is moved from the RDK TCP
        origin to forcediff's TCP origin: m_tcp = R^T (m_rdk - p × f_rdk), p = origin offset.
        """
        w = self.rdk_wrench_sign * np.asarray(wrench_rdk, dtype=np.float64)
        if w.shape != (6,):
            raise ValueError(f"RDK wrench must have 6 values, got shape {w.shape}")
        R, p = self.T_rdktcp_tcp[:3, :3], self.T_rdktcp_tcp[:3, 3]
        f, m = w[:3], w[3:]
        return np.concatenate([R.T @ f, R.T @ (m - np.cross(p, f))]).astype(np.float32)

    def schema_to_rdk_wrench(self, wrench) -> np.ndarray:
        """Inverse of :meth:`rdk_to_schema_wrench` (for stand-ins and tests)."""
        w = np.asarray(wrench, dtype=np.float64)
        R, p = self.T_rdktcp_tcp[:3, :3], self.T_rdktcp_tcp[:3, 3]
        f = R @ w[:3]
        m = R @ w[3:] + np.cross(p, f)
        return self.rdk_wrench_sign * np.concatenate([f, m])

    # ------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return {"format": "forcediff.hardware.frames/1",
                "T_base_cabinet": self.T_base_cabinet.tolist(),
                "T_rdktcp_tcp": self.T_rdktcp_tcp.tolist(),
                "rdk_wrench_sign": float(self.rdk_wrench_sign)}

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path) -> "RdkFrames":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            return cls(np.asarray(d["T_base_cabinet"]), np.asarray(d["T_rdktcp_tcp"]),
                       float(d.get("rdk_wrench_sign", 1.0)))
        except FileNotFoundError as e:
            raise FileNotFoundError(f"frames file not found: {path} (run the three-point "
                                    "calibration, see forcediff/hardware/frames.py)") from e
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f"frames file {path} is malformed: {e}") from e


def cabinet_from_three_points(p_left, p_right, p_back, expected_width_m: float | None = None,
                              width_tol_m: float = 0.01) -> np.ndarray:
    """T_base_cabinet (4, 4) from three touched shelf-floor points in the base frame (m).

    See the module docstring for which points. Raises ValueError when the points are
    degenerate, the resulting +z points down in the base frame, or (when
    ``expected_width_m`` is given) the opening width differs by more than ``width_tol_m``.
    """
    pl, pr, pb = (np.asarray(p, dtype=np.float64) for p in (p_left, p_right, p_back))
    y = pl - pr
    width = np.linalg.norm(y)
    if width < 1e-3:
        raise ValueError("P_left and P_right coincide")
    if expected_width_m is not None and abs(width - expected_width_m) > width_tol_m:
        raise ValueError(f"touched opening width {width:.4f} m differs from the expected "
                         f"{expected_width_m:.4f} m by more than {width_tol_m} m: wrong points?")
    y /= width
    d = pb - pl
    x = d - (d @ y) * y
    if np.linalg.norm(x) < 0.02:
        raise ValueError("P_back must lie at least 2 cm into the cabinet from the opening")
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    if z[2] < 0:
        raise ValueError("the computed cabinet +z points down in the base frame: check the "
                         "order of P_left and P_right")
    return make_transform(np.stack([x, y, z], axis=1), (pl + pr) / 2)


def _main(argv=None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description="Compute the cabinet frame from three touched points "
                                 "(base-frame positions of the cup, m) and write a frames file.")
    ap.add_argument("command", choices=["calibrate"])
    ap.add_argument("--left", type=float, nargs=3, required=True)
    ap.add_argument("--right", type=float, nargs=3, required=True)
    ap.add_argument("--back", type=float, nargs=3, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--expected-width", type=float, default=None)
    a = ap.parse_args(argv)
    T = cabinet_from_three_points(a.left, a.right, a.back, a.expected_width)
    RdkFrames(T_base_cabinet=T).save(a.out)
    print(f"wrote {a.out}:\n{np.array2string(T, precision=4)}")


if __name__ == "__main__":
    _main()
