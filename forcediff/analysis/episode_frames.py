"""Frames of an evaluation video: labelled panels, the episode time, and the outcome at the end.

One frame (uint8 RGB, ``(FRAME_HEADER_PX + LABEL_PX + height, W, 3)``)::

    | t = 12.3 s   step 123                         policy name     |   header (time; outcome at the end)
    | external view     | eye-in-hand camera | tactile: normal force |   panel labels
    | (render, if any)  | (96 x 96 camera)   | left pad | right pad  |   panels, ``height`` px high
    |                   |                    |  7 x 7 taxels, 0-5 N  |

The tactile panel shows each pad's 7 x 7 normal forces (compression, 0 to
:data:`TACTILE_VIDEO_MAX_N` N on a fixed colour scale, taxel ``i`` at row ``i // 7``, column
``i % 7``) with the pad's summed normal force written below it.
"""

from __future__ import annotations

import numpy as np

from forcediff.schema import AXIS_Z, LEFT, N_TAXELS, RIGHT

FRAME_HEADER_PX = 26
"""Height of the header bar (time, step, outcome), pixels."""
LABEL_PX = 20
"""Height of the panel-label bar, pixels."""
TACTILE_VIDEO_MAX_N = 5.0
"""Normal force (N, compression) at the top of the tactile colour scale."""
TAXEL_GRID = 7
"""Taxels per side of a pad (7 x 7 = 49)."""
OUTCOME_RGB = {"success": (60, 200, 90), "timeout": (235, 180, 40), "excessive_force": (230, 60, 50),
               "fault": (170, 120, 230)}
"""Header colour of each outcome (RGB)."""
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
assert N_TAXELS == TAXEL_GRID * TAXEL_GRID


def _text(img: np.ndarray, s: str, x: int, y: int, scale: float = 0.5, rgb=(255, 255, 255)) -> None:
    import cv2

    cv2.putText(img, s, (x, y), _FONT, scale, rgb, 1, cv2.LINE_AA)


def _resize(img: np.ndarray, height: int) -> np.ndarray:
    import cv2

    if img.shape[0] == height:
        return img
    w = int(round(img.shape[1] * height / img.shape[0]))
    interp = cv2.INTER_NEAREST if img.shape[0] < 64 else cv2.INTER_LINEAR
    return cv2.resize(img, (w, height), interpolation=interp)


def tactile_panel(forces: np.ndarray, height: int) -> np.ndarray:
    """The two pads' normal-force maps side by side, ``(height, ~height, 3)`` uint8 RGB.

    Args:
        forces: (2, 49, 3) tactile forces in N, sensor frames (compression is negative z).
        height: panel height in pixels; each pad map is a square of about ``0.42 * height``.
    """
    import cv2

    f = np.asarray(forces, dtype=np.float64)
    side = max(TAXEL_GRID, int(0.42 * height) // TAXEL_GRID * TAXEL_GRID)
    pad_w = side + 16
    panel = np.full((height, 2 * pad_w, 3), 24, np.uint8)
    for col, (pad, name) in enumerate(((LEFT, "left"), (RIGHT, "right"))):
        normal = np.clip(-f[pad, :, AXIS_Z], 0.0, TACTILE_VIDEO_MAX_N)
        grid = (normal.reshape(TAXEL_GRID, TAXEL_GRID) / TACTILE_VIDEO_MAX_N * 255).astype(np.uint8)
        rgb = cv2.applyColorMap(grid, cv2.COLORMAP_INFERNO)[..., ::-1]
        rgb = cv2.resize(rgb, (side, side), interpolation=cv2.INTER_NEAREST)
        x0, y0 = col * pad_w + 8, 18
        panel[y0:y0 + side, x0:x0 + side] = rgb
        _text(panel, name, x0, 13, 0.4)
        _text(panel, f"sum {normal.sum():.1f} N", x0, y0 + side + 16, 0.42)
    # colour scale: 0 .. TACTILE_VIDEO_MAX_N N
    y0 = 18 + side + 26
    if y0 + 10 < height:
        ramp = np.linspace(0, 255, panel.shape[1] - 16).astype(np.uint8)[None, :].repeat(8, 0)
        panel[y0:y0 + 8, 8:-8] = cv2.applyColorMap(ramp, cv2.COLORMAP_INFERNO)[..., ::-1]
        if y0 + 24 < height:
            _text(panel, "0", 8, y0 + 22, 0.4)
            _text(panel, f"{TACTILE_VIDEO_MAX_N:g} N", panel.shape[1] - 40, y0 + 22, 0.4)
    return panel


def compose_frame(panels: list[tuple[str, np.ndarray]], t_s: float, step: int, title: str = "",
                  height: int = 256) -> np.ndarray:
    """Labelled panels side by side under a header with the episode time.

    Args:
        panels: (label, (H, W, 3) uint8 image) pairs, resized to ``height`` (nearest-neighbour
            below 64 px, so small camera images stay sharp).
        t_s: episode time, s; step: control step.
        title: right-aligned header text (the policy's name).
    """
    imgs = [_resize(np.ascontiguousarray(p[..., :3], dtype=np.uint8), height) for _, p in panels]
    width = sum(i.shape[1] for i in imgs)
    frame = np.zeros((FRAME_HEADER_PX + LABEL_PX + height, width, 3), np.uint8)
    frame[FRAME_HEADER_PX:FRAME_HEADER_PX + LABEL_PX] = 48
    x = 0
    for (label, _), img in zip(panels, imgs):
        frame[FRAME_HEADER_PX + LABEL_PX:, x:x + img.shape[1]] = img
        _text(frame, label, x + 4, FRAME_HEADER_PX + LABEL_PX - 6, 0.42)
        x += img.shape[1]
    _text(frame, f"t = {t_s:5.1f} s   step {step}", 6, FRAME_HEADER_PX - 8, 0.55)
    if title:
        _text(frame, title, max(0, width - 9 * len(title) - 6), FRAME_HEADER_PX - 8, 0.5, (200, 200, 200))
    return frame


def outcome_frame(last: np.ndarray, outcome: str, t_s: float | None) -> np.ndarray:
    """``last`` (a :func:`compose_frame` frame) with the header replaced by the outcome, in its
    colour (:data:`OUTCOME_RGB`), and the success time when there is one."""
    frame = last.copy()
    frame[:FRAME_HEADER_PX] = OUTCOME_RGB.get(outcome, (128, 128, 128))
    text = outcome.replace("_", " ").upper() + (f" at {t_s:.1f} s" if t_s is not None else "")
    _text(frame, text, 6, FRAME_HEADER_PX - 7, 0.6, (0, 0, 0))
    return frame
