"""Tactile image (paper §III.B) and the operator's excessive-force image (paper Fig. 5).

Tactile image: each 7x7 array (49 taxels) is padded with one zero-force taxel to 50 and laid
out as a 10x5 block, taxel i at row i // 5, column i % 5; the left block fills rows 0–9 and
the right block rows 10–19 -> (20, 5, 3) uint8 RGB:
  R = normal z mapped from [0 N, −5 N] to [0, 255] (compression is negative),
  G = shear y, left [−1, 1] N -> [0, 255], right flipped [1, −1] N -> [0, 255],
  B = shear x, [−1, 1] N -> [0, 255];
clipped to the range and truncated, so 0 N shear is 127 and the pad taxel is (0, 127, 127).
"""

from __future__ import annotations

import numpy as np

from forcediff.safety import F_NET, F_PEAK, WARNING_FRACTION
from forcediff.schema import AXIS_X, AXIS_Y, AXIS_Z, LEFT, N_TACTILE_SENSORS, N_TAXELS, RIGHT

NORMAL_RANGE_N: tuple[float, float] = (0.0, -5.0)
"""Normal force range mapped to R in [0, 255]: 0 N -> 0, −5 N -> 255."""
SHEAR_RANGE_N: tuple[float, float] = (-1.0, 1.0)
"""Shear range mapped to G/B in [0, 255]."""
PADDED_TAXELS: int = 50
BLOCK_ROWS, BLOCK_COLS = 10, 5
TACTILE_IMAGE_SHAPE: tuple[int, int, int] = (N_TACTILE_SENSORS * BLOCK_ROWS, BLOCK_COLS, 3)
"""(20, 5, 3)."""
# Sign applied to y shear before mapping: the right sensor's y points down the end-effector.
_Y_SIGN = np.array([1.0, -1.0])
assert _Y_SIGN[LEFT] == 1.0 and _Y_SIGN[RIGHT] == -1.0


def _to_byte(v, lo: float, hi: float):
    """Map v in [lo, hi] linearly to [0, 255], clip, truncate (numpy float64 in)."""
    return np.floor(np.clip((v - lo) / (hi - lo), 0.0, 1.0) * 255.0)


def tactile_image(forces) -> np.ndarray:
    """Triaxial forces (..., 2, 49, 3) N, sensor frames -> uint8 image (..., 20, 5, 3)."""
    f = np.asarray(forces, dtype=np.float64)
    if f.shape[-3:] != (N_TACTILE_SENSORS, N_TAXELS, 3):
        raise ValueError(f"tactile forces must have shape (..., 2, 49, 3), got {f.shape}")
    lead = f.shape[:-3]
    img = np.empty(lead + (N_TACTILE_SENSORS, PADDED_TAXELS, 3), dtype=np.float64)
    img[..., :N_TAXELS, 0] = _to_byte(f[..., AXIS_Z], *NORMAL_RANGE_N)
    y = f[..., AXIS_Y] * _Y_SIGN.reshape((2, 1))
    img[..., :N_TAXELS, 1] = _to_byte(y, *SHEAR_RANGE_N)
    img[..., :N_TAXELS, 2] = _to_byte(f[..., AXIS_X], *SHEAR_RANGE_N)
    img[..., N_TAXELS:, :] = [_to_byte(0.0, *NORMAL_RANGE_N), _to_byte(0.0, *SHEAR_RANGE_N),
                              _to_byte(0.0, *SHEAR_RANGE_N)]
    return img.astype(np.uint8).reshape(lead + TACTILE_IMAGE_SHAPE)


def tactile_image_torch(forces):
    """Torch twin of :func:`tactile_image`: (..., 2, 49, 3) float N -> uint8 (..., 20, 5, 3).

    Bit-identical to the numpy version (computed in float64 on the tensor's device)."""
    import torch

    if tuple(forces.shape[-3:]) != (N_TACTILE_SENSORS, N_TAXELS, 3):
        raise ValueError(f"tactile forces must have shape (..., 2, 49, 3), got {tuple(forces.shape)}")
    f = forces.to(torch.float64)

    def to_byte(v, lo, hi):
        return torch.floor(torch.clamp((v - lo) / (hi - lo), 0.0, 1.0) * 255.0)

    y_sign = f.new_tensor(_Y_SIGN).reshape(2, 1)
    chans = torch.stack([to_byte(f[..., AXIS_Z], *NORMAL_RANGE_N),
                         to_byte(f[..., AXIS_Y] * y_sign, *SHEAR_RANGE_N),
                         to_byte(f[..., AXIS_X], *SHEAR_RANGE_N)], dim=-1)
    pad_val = f.new_tensor([float(_to_byte(0.0, *NORMAL_RANGE_N)),
                            float(_to_byte(0.0, *SHEAR_RANGE_N)),
                            float(_to_byte(0.0, *SHEAR_RANGE_N))])
    pad = pad_val.expand(*chans.shape[:-2], PADDED_TAXELS - N_TAXELS, 3)
    img = torch.cat([chans, pad], dim=-2)
    return img.to(torch.uint8).reshape(*forces.shape[:-3], *TACTILE_IMAGE_SHAPE)


def excessive_force_image(f_peak_left: float, f_net: float, f_peak_right: float,
                          height: int = 40, width: int = 120,
                          warning_fraction: float = WARNING_FRACTION) -> np.ndarray:
    """The operator's warning image: left | centre | right thirds, uint8 (height, width, 3) RGB.

    Each third is grey from black (0 N) to white (warning_fraction x its threshold: F_PEAK for
    the sides, F_NET for the centre) and solid red beyond that.

    Args:
        f_peak_left: peak taxel force of the left sensor, N.
        f_net: net wrench force, N.
        f_peak_right: peak taxel force of the right sensor, N.
    """
    img = np.zeros((height, width, 3), dtype=np.uint8)
    edges = np.linspace(0, width, 4).round().astype(int)
    for part, (force, threshold) in enumerate(((f_peak_left, F_PEAK), (f_net, F_NET),
                                               (f_peak_right, F_PEAK))):
        frac = max(float(force), 0.0) / (warning_fraction * threshold)
        colour = (255, 0, 0) if frac > 1.0 else (int(frac * 255),) * 3
        img[:, edges[part]:edges[part + 1]] = colour
    return img
