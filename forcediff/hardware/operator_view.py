"""The operator's view (paper Fig. 5): eye-in-hand image, both tactile images, the
excessive-force image and the suction state in one frame, shown in a pygame window.

:func:`compose_operator_frame` builds the frame (pure numpy + OpenCV text, testable);
:class:`OperatorView` keeps the per-sensor force averages over the reaction window (like the
:class:`~forcediff.safety.ImpulseMonitor`) and draws into an :class:`OperatorWindow`
(pygame; opencv-python-headless cannot open windows). It works with the simulator and the
real robot alike: it only reads schema observations. Run headless with
``SDL_VIDEODRIVER=dummy``. The window draws into a software framebuffer
(:data:`WINDOW_SDL_HINTS`), so it shares a process with MuJoCo's offscreen renderer on a real
X server.

Layout (scale s, default 3): camera (128 s square) on the left; on the right, top to
bottom: the left and right tactile blocks side by side (each 10x5 taxels, 16 s/3 px per
taxel), the excessive-force image (left | net | right), and the suction bar (green when
the binary grasp signal is 1, with the line pressure in kPa).
"""

from __future__ import annotations

import os
from collections import deque

import numpy as np

from forcediff.safety import DT_REACT
from forcediff.schema import CONTROL_HZ, LEFT, RIGHT, binary_pressure
from forcediff.tactile import BLOCK_ROWS, excessive_force_image, tactile_image

TAXEL_PX = 16
"""Pixels per tactile-image taxel at scale 3 (the tactile blocks are 160 x 80 px)."""
GRASP_COLOUR = (40, 200, 60)
IDLE_COLOUR = (90, 90, 90)
WINDOW_SDL_HINTS: dict[str, str] = {"SDL_FRAMEBUFFER_ACCELERATION": "0"}
"""SDL hints the operator window opens with, unless the environment sets them: a software
framebuffer. With an accelerated one SDL gives the window its own OpenGL context, and on a real
X server that context and MuJoCo's offscreen renderer (EGL or GLX) in the same process refuse
each other, whichever comes first (``BadAccess ... X_GLXMakeCurrent`` when the window is
drawn, or ``EGL_BAD_ACCESS`` when the renderer starts). The frame is a numpy image blitted once
per control step, so acceleration gains nothing here."""


def _up(img: np.ndarray, k: int) -> np.ndarray:
    """Nearest-neighbour upscaling by an integer factor."""
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def layout(scale: int = 3) -> dict[str, tuple[int, int, int, int]]:
    """Regions (y, x, h, w) of the composed frame, px."""
    cam = 128 * scale
    tp = TAXEL_PX * scale // 3
    th, tw = BLOCK_ROWS * tp, 5 * tp
    x0 = cam + 10
    wf = 2 * tw + 10
    return {"camera": (0, 0, cam, cam),
            "tactile_left": (0, x0, th, tw),
            "tactile_right": (0, x0 + tw + 10, th, tw),
            "force": (th + 10, x0, 40 * scale // 3, wf),
            "pressure": (th + 20 + 40 * scale // 3, x0, 30 * scale // 3, wf),
            "size": (max(cam, th + 30 + 70 * scale // 3), x0 + wf + 10, 0, 0)}


def compose_operator_frame(camera, tactile, pressure_kpa: float, f_peak_left: float, f_net: float,
                           f_peak_right: float, scale: int = 3, text: str | None = None) -> np.ndarray:
    """One operator frame, uint8 RGB (H, W, 3).

    Args:
        camera: (128, 128, 3) uint8 RGB.
        tactile: (2, 49, 3) N, sensor frames.
        pressure_kpa: suction line gauge pressure.
        f_peak_left, f_net, f_peak_right: forces for the excessive-force image, N.
        text: optional status line drawn under the camera image.
    """
    import cv2

    L = layout(scale)
    H, W = L["size"][:2]
    frame = np.full((H, W, 3), 24, np.uint8)

    def put(name, img):
        y, x, h, w = L[name]
        frame[y:y + h, x:x + w] = img

    put("camera", _up(np.asarray(camera, np.uint8), scale))
    timg = tactile_image(tactile)
    tp = TAXEL_PX * scale // 3
    put("tactile_left", _up(timg[:BLOCK_ROWS], tp))
    put("tactile_right", _up(timg[BLOCK_ROWS:], tp))
    y, x, h, w = L["force"]
    put("force", excessive_force_image(f_peak_left, f_net, f_peak_right, height=h, width=w))
    grasp = bool(binary_pressure(pressure_kpa))
    y, x, h, w = L["pressure"]
    frame[y:y + h, x:x + w] = GRASP_COLOUR if grasp else IDLE_COLOUR
    label = f"{'GRASP' if grasp else 'open'} {pressure_kpa:+.1f} kPa"
    cv2.putText(frame, label, (x + 4, y + h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale / 3,
                (255, 255, 255), 1, cv2.LINE_AA)
    if text:
        cv2.putText(frame, text, (4, min(H - 4, L["camera"][2] - 6)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45 * scale / 3, (255, 255, 0), 1, cv2.LINE_AA)
    return frame


class OperatorWindow:
    """A pygame window showing RGB frames. ``poll()`` returns pending non-key events' types
    (key events are left to :class:`~forcediff.hardware.keyboard.KeyboardInput`).

    Opens with :data:`WINDOW_SDL_HINTS` (set in this process's environment, where SDL reads
    hints, before the display starts; a value already set there is kept)."""

    def __init__(self, title: str = "forcediff operator view"):
        import pygame

        for name, value in WINDOW_SDL_HINTS.items():
            os.environ.setdefault(name, value)
        self.pg = pygame
        pygame.display.init()
        pygame.display.set_caption(title)
        self.screen = None
        self.closed = False

    def show(self, frame: np.ndarray) -> None:
        pg = self.pg
        h, w = frame.shape[:2]
        if self.screen is None or self.screen.get_size() != (w, h):
            self.screen = pg.display.set_mode((w, h))
        pg.surfarray.blit_array(self.screen, np.ascontiguousarray(frame.transpose(1, 0, 2)))
        pg.display.flip()

    def poll(self) -> list[int]:
        pg = self.pg
        types = [ev.type for ev in pg.event.get(exclude=(pg.KEYDOWN, pg.KEYUP))]
        if pg.QUIT in types:
            self.closed = True
        return types

    def pixels(self) -> np.ndarray:
        """What is on screen, (H, W, 3) uint8 RGB."""
        return self.pg.surfarray.array3d(self.screen).transpose(1, 0, 2)

    def close(self) -> None:
        self.pg.display.quit()


class OperatorView:
    """Feeds schema observations to the composed frame and (optionally) a window.

    Per-sensor peak forces and the net force are averaged over the last DT_REACT·fs samples,
    as the impulse monitor averages them, so the warning colours match what the monitor judges.
    """

    def __init__(self, window: OperatorWindow | None = None, scale: int = 3, fs: float = CONTROL_HZ):
        self.window = window
        self.scale = scale
        n = max(1, int(round(DT_REACT * fs)))
        self._left, self._net, self._right = (deque([0.0] * n, maxlen=n) for _ in range(3))
        self.last_frame: np.ndarray | None = None

    def reset(self) -> None:
        for d in (self._left, self._net, self._right):
            d.extend([0.0] * d.maxlen)

    def update(self, obs, text: str | None = None) -> np.ndarray:
        t = np.asarray(obs["tactile"], dtype=np.float64)
        peaks = np.linalg.norm(t, axis=-1).max(axis=-1)
        self._left.append(float(peaks[LEFT]))
        self._right.append(float(peaks[RIGHT]))
        self._net.append(float(np.linalg.norm(np.asarray(obs["wrench"], dtype=np.float64)[:3])))
        frame = compose_operator_frame(obs["camera"], t, float(np.asarray(obs["pressure"]).reshape(-1)[0]),
                                       float(np.mean(self._left)), float(np.mean(self._net)),
                                       float(np.mean(self._right)), self.scale, text)
        self.last_frame = frame
        if self.window is not None:
            self.window.show(frame)
            self.window.poll()
        return frame
