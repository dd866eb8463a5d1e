"""Chunks the operator commands: straight set-point ramps from the measured TCP pose."""

from __future__ import annotations

import numpy as np

from forcediff.schema import make_action


def ramp(start_xy, end_xy, yaw0: float, yaw1: float, z0: float, z1: float, suction: bool,
         n: int) -> np.ndarray:
    """``n`` actions (n, 8) whose TCP target moves linearly from ``start_xy`` (m) at yaw
    ``yaw0`` (rad), height ``z0`` (m) to ``end_xy``, ``yaw1``, ``z1`` (reached at the last
    action), suction constant."""
    s = np.asarray(start_xy, dtype=np.float64)
    e = np.asarray(end_xy, dtype=np.float64)
    out = np.empty((n, 8), dtype=np.float32)
    for i in range(n):
        a = (i + 1) / n
        xy = s + a * (e - s)
        out[i] = make_action([xy[0], xy[1], z0 + a * (z1 - z0)], yaw0 + a * (yaw1 - yaw0), suction)
    return out


def limit_step(delta, max_len: float) -> np.ndarray:
    """``delta`` (2,) m shortened to at most ``max_len`` m (direction kept)."""
    d = np.asarray(delta, dtype=np.float64)
    n = float(np.linalg.norm(d))
    return d if n <= max_len or n == 0.0 else d * (max_len / n)


def rotate(v_tcp, yaw: float) -> np.ndarray:
    """A planar vector (2,) in the TCP frame (x forward, y left) in the cabinet frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * v_tcp[0] - s * v_tcp[1], s * v_tcp[0] + c * v_tcp[1]])
