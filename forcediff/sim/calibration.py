"""Small hand-made scenes and scripted motions used to calibrate and test the physics and
sensors (free slide, jammed cluster, tipping, skin contacts). Not part of the task."""

from __future__ import annotations

import numpy as np

from forcediff.schema import make_action
from forcediff.sim.scene import Placement, Scene


def custom_scene(objects, seed: int = 0) -> Scene:
    """A Scene from [(kind, x, y[, yaw]), ...]; the first entry plays the target's role."""
    ps = []
    for o in objects:
        kind, x, y = o[0], float(o[1]), float(o[2])
        yaw = float(o[3]) if len(o) > 3 else 0.0
        ps.append(Placement(kind, (-1, -1), x, y, yaw))
    return Scene(seed, ps[0], tuple(ps[1:]))


def move_to(env, pos, yaw: float = 0.0, suction: bool = False, speed: float = 0.05,
            max_steps: int = 400, settle: int = 3):
    """Drive the TCP target in a straight line to ``pos`` at ``speed`` m/s through
    ``env.step``; returns the list of (obs, info) per step. Stops early if the episode ends."""
    out = []
    start = np.array(env.privileged()["setpoint"][:3])
    pos = np.asarray(pos, dtype=np.float64)
    n = int(np.ceil(np.linalg.norm(pos - start) / (speed * 0.1))) + settle
    for i in range(1, min(n, max_steps) + 1):
        frac = min(1.0, i / max(n - settle, 1))
        obs, _, term, trunc, info = env.step(make_action(start + frac * (pos - start), yaw, suction))
        out.append((obs, info))
        if term or trunc:
            break
    return out
