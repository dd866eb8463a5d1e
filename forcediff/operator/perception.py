"""What the operator sees: the red target in the eye-in-hand image, and the excessive-force
image's three portions.

The target is the only red object in the scene. :func:`see_target` finds its pixels and turns
them into a bearing and a rough range; :func:`force_portions` reads the paper's excessive-force
image (:func:`forcediff.tactile.excessive_force_image`) as three numbers and three warnings,
with the one 80 % rule of :data:`forcediff.safety.WARNING_FRACTION`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from forcediff.operator.knowledge import CAMERA_FOVY_DEG, TARGET_WIDTH
from forcediff.safety import F_NET, F_PEAK, WARNING_FRACTION, net_force
from forcediff.schema import LEFT, RIGHT

MIN_RED_PIXELS: int = 12
CUP_PATCH: tuple[float, float, float, float] = (0.88, 1.0, 0.40, 0.60)
"""What stands right in front of the suction cup appears in the image's bottom centre (rows
from / to, columns from / to as fractions of the height / width): the camera sits 3.8 cm above
the cup and 1 cm behind it, tilted down 12°, so its lowest ray meets the cup's height ~2 cm
ahead of the cup and the shelf floor ~7 cm ahead; a short obstacle in front shows its top there."""
"""Fewer red pixels than this (of 128 x 128) count as not visible."""


@dataclass(frozen=True)
class TargetView:
    """The red target as seen in one image.

    Attributes:
        visible: enough red pixels to act on.
        pixels: red pixel count.
        fill: fraction of the image that is red, 0..1.
        centre_u: horizontal centre of the red region (mid-point of its extent in the row of
            widest extent), px from the image's left edge; NaN when not visible.
        width_px: horizontal extent of that row, px.
        touches_left, touches_right: the red region reaches the image's left / right edge.
        bearing: angle from the camera's axis to ``centre_u``, rad, positive to the left (+y of
            the TCP frame); 0 when not visible.
        range_m: rough distance to the target's face from its apparent width, m (inf when
            not visible; only a lower bound while it touches an image edge).
        ahead: fraction of red in :data:`CUP_PATCH`, where what stands right in front of the
            suction cup appears.
    """

    visible: bool
    pixels: int
    fill: float
    centre_u: float
    width_px: int
    touches_left: bool
    touches_right: bool
    bearing: float
    range_m: float
    ahead: float = 0.0


def red_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of the target's red in an RGB image (H, W, 3) uint8 -> (H, W) bool: red clearly
    above both green and blue (the floor, walls and yellow boxes have high green)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {img.shape}")
    r, g, b = (img[..., c].astype(np.int16) for c in range(3))
    return (r >= 60) & (r > 2 * g + 10) & (r > 2 * b + 10)


def focal_px(width: int) -> float:
    """Focal length of the eye-in-hand camera in pixels for an image ``width`` px wide."""
    return 0.5 * width / math.tan(math.radians(CAMERA_FOVY_DEG) / 2)


def see_target(image: np.ndarray) -> TargetView:
    """Find the red target in one eye-in-hand image (H, W, 3) uint8."""
    mask = red_mask(image)
    h, w = mask.shape
    n = int(mask.sum())
    if n < MIN_RED_PIXELS:
        return TargetView(False, n, n / mask.size, math.nan, 0, False, False, 0.0, math.inf)
    rows = np.flatnonzero(mask.any(axis=1))
    widths = []
    for r in rows:
        cols = np.flatnonzero(mask[r])
        widths.append((cols[-1] - cols[0] + 1, cols[0], cols[-1]))
    width, left, right = max(widths)
    centre = 0.5 * (left + right)
    f = focal_px(w)
    bearing = -math.atan((centre - (w - 1) / 2) / f)
    range_m = TARGET_WIDTH * f / max(width, 1)
    r0, r1, c0, c1 = CUP_PATCH
    ahead = float(mask[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)].mean())
    return TargetView(True, n, n / mask.size, float(centre), int(width), bool(left == 0),
                      bool(right == w - 1), float(bearing), float(range_m), ahead)


@dataclass(frozen=True)
class ForcePortions:
    """The excessive-force image read as numbers: the left and right portions show each
    skin's peak taxel force, the centre the net force, each as a fraction of its threshold
    (F_PEAK, F_NET); a portion warns (shows red) beyond WARNING_FRACTION."""

    left: float
    centre: float
    right: float

    @property
    def warn_left(self) -> bool:
        return self.left > WARNING_FRACTION

    @property
    def warn_centre(self) -> bool:
        return self.centre > WARNING_FRACTION

    @property
    def warn_right(self) -> bool:
        return self.right > WARNING_FRACTION

    @property
    def any_warning(self) -> bool:
        return self.warn_left or self.warn_centre or self.warn_right


def force_portions(tactile: np.ndarray, wrench: np.ndarray) -> ForcePortions:
    """The portions of one observation: tactile (2, 49, 3) N, wrench (6,) N / N·m."""
    t = np.linalg.norm(np.asarray(tactile, dtype=np.float64), axis=-1)
    return ForcePortions(left=float(t[LEFT].max()) / F_PEAK,
                         centre=float(net_force(wrench)) / F_NET,
                         right=float(t[RIGHT].max()) / F_PEAK)
