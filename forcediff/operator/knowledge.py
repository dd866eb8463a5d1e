"""What the operator knows before an episode starts: fixed task knowledge, the same in every
scene (the paper's demonstrator knew the cabinet, the home pose and the arm's speed limits; they
did not see the scene from outside).

Distances in m, cabinet frame (docs/conventions.md). ``tests/test_operator.py`` checks that
each value equals the simulator's own definition, which this package must not import.
"""

from __future__ import annotations

import math

SHELF_WIDTH: float = 0.38
"""Shelf width along y, m (walls at y = ±SHELF_WIDTH / 2)."""
SHELF_DEPTH: float = 0.53
"""Shelf depth along x, m (opening at x = 0, back wall at x = SHELF_DEPTH)."""
CELL_WIDTH: float = SHELF_WIDTH / 5
"""One column of the shelf's 5 x 7 grid, m (7.6 cm)."""
TARGET_ROW_X: float = SHELF_DEPTH * 6.5 / 7
"""The target stands in the back row, centred at this depth, m (≈ 0.49)."""
TARGET_LANES: tuple[float, float, float] = (CELL_WIDTH, 0.0, -CELL_WIDTH)
"""y of the three middle columns where the target can stand, m (left, centre, right)."""
TARGET_WIDTH: float = 0.07
"""Rough width of the target as it faces the camera (tea box side 7.5 cm, cans 5.7–6.6 cm), m."""
CAMERA_FOVY_DEG: float = 80.0
"""Field of view of the eye-in-hand camera (square image, so horizontal = vertical), deg."""
CAMERA_BEHIND_TCP: float = 0.01
"""The camera sits this far behind the suction cup along the end-effector, m."""
MAX_SPEED_SHELF: float = 0.05
"""Speed the operator allows itself inside the shelf, m/s (the arm allows 0.25)."""
MAX_SPEED_OUTSIDE: float = 0.075
"""Speed outside the shelf (carrying, going home), m/s."""
MAX_YAW: float = math.radians(30.0)
"""Largest yaw the operator turns the end-effector to inside the shelf, rad."""
