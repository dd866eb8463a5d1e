"""The one table of scene objects: shapes, footprints, heights, masses, colours (docs/sim.md).

Footprints are the paper's (§V.A). Everything else is a documented modelling choice:

* Cans are full aluminium beverage cans standing upright: 355 ml (r 3.30 cm, h 12.2 cm,
  0.37 kg) for the blue and the red large can, 330 ml "sleek" cans (r ≈ 2.9 cm,
  h 14.6 cm, 0.345 kg) for the green and the red small can.
* Boxes are square-footprint cardboard boxes standing upright. The yellow tea box nearly
  fills a 7.6 x 7.57 cm cell (side 7.55 cm), 12.5 cm tall, 0.20 kg (a box of loose tea or
  100 bags). The red tea box is the same product, slightly smaller (side 7.47 cm). The black
  box (side 6.40 cm, 10 cm tall, 0.25 kg) is a small packaged good.
* All heights are well below the 32 cm ceiling; all objects are stable against tipping
  under an ordinary push (tipping needs mu * push height > half width, see sim README).

The friction coefficients live with the physics model in :mod:`forcediff.sim.mjcf`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectKind:
    """One object kind.

    Attributes:
        name: kind key ("blue", ..., "red_tea_box").
        role: "obstacle" or "target".
        shape: "can" (vertical cylinder) or "box" (square footprint, axis-aligned).
        footprint_cm2: floor footprint area from the paper, cm².
        height: m.
        mass: kg.
        rgba: display colour.
    """

    name: str
    role: str
    shape: str
    footprint_cm2: float
    height: float
    mass: float
    rgba: tuple[float, float, float, float]

    @property
    def footprint(self) -> float:
        """Footprint area, m²."""
        return self.footprint_cm2 * 1e-4

    @property
    def radius(self) -> float:
        """Can radius (m) from the footprint; for a box, half the side."""
        if self.shape == "can":
            return math.sqrt(self.footprint / math.pi)
        return 0.5 * math.sqrt(self.footprint)

    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Half extents of the bounding box at yaw 0 (x, y, z), m."""
        r = self.radius
        return (r, r, 0.5 * self.height)


_BLUE = (0.10, 0.30, 0.85, 1.0)
_GREEN = (0.10, 0.60, 0.25, 1.0)
_BLACK = (0.06, 0.06, 0.07, 1.0)
_YELLOW = (0.95, 0.80, 0.10, 1.0)
_RED = (0.85, 0.08, 0.08, 1.0)

OBJECT_KINDS: dict[str, ObjectKind] = {
    k.name: k
    for k in (
        ObjectKind("blue", "obstacle", "can", 34.26, 0.122, 0.370, _BLUE),
        ObjectKind("green", "obstacle", "can", 26.32, 0.146, 0.345, _GREEN),
        ObjectKind("black", "obstacle", "box", 40.97, 0.100, 0.250, _BLACK),
        ObjectKind("yellow", "obstacle", "box", 57.03, 0.125, 0.200, _YELLOW),
        ObjectKind("red_tea_box", "target", "box", 55.87, 0.125, 0.200, _RED),
        ObjectKind("red_large_can", "target", "can", 34.25, 0.122, 0.370, _RED),
        ObjectKind("red_small_can", "target", "can", 25.87, 0.146, 0.345, _RED),
    )
}
"""Every object kind, keyed by name."""

OBSTACLE_KINDS: tuple[str, ...] = ("blue", "green", "black", "yellow")
TARGET_KINDS: tuple[str, ...] = ("red_tea_box", "red_large_can", "red_small_can")
