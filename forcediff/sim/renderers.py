"""The GL renderers of a :class:`~forcediff.sim.env.CabinetEnv`: the eye-in-hand camera
(``CAMERA_SIZE`` x ``CAMERA_SIZE``, optionally warped like a fisheye lens) and the external
views (``render_size``). Each renderer is made on first use for the env's current model and
released by :meth:`EnvRenderers.close`, which the env calls whenever it builds a scene's model.
"""

from __future__ import annotations

import time

import numpy as np

from forcediff.schema import CAMERA_SIZE
from forcediff.sim import gl


class EnvRenderers:
    """The env's two renderers and the render time they take.

    Args:
        render_size: (width, height) of the external views, px.
        fisheye: warp the eye-in-hand image (:meth:`warp`).
        timing: the env's timing counters; ``"render"`` (s) and ``"frames"`` (eye-in-hand
            images) are added to.
    """

    def __init__(self, render_size: tuple[int, int], fisheye: bool, timing: dict):
        self.render_size = render_size
        self.fisheye = fisheye
        self.timing = timing
        self.camera_renderer = None
        self.external_renderer = None
        self._fisheye_maps = None

    def camera(self, model, data) -> np.ndarray:
        """The eye-in-hand image of ``data``, (CAMERA_SIZE, CAMERA_SIZE, 3) uint8."""
        t0 = time.perf_counter()
        if self.camera_renderer is None:
            self.camera_renderer = gl.make_renderer(model, CAMERA_SIZE, CAMERA_SIZE)
        self.camera_renderer.update_scene(data, camera="eye_in_hand")
        img = self.camera_renderer.render()
        if self.fisheye:
            img = self.warp(img)
        self.timing["render"] += time.perf_counter() - t0
        self.timing["frames"] += 1
        return img

    def view(self, model, data, camera: str, scene_option) -> np.ndarray:
        """The named camera of the model at ``render_size``, (H, W, 3) uint8, drawn with
        ``scene_option`` (a ``mujoco.MjvOption``, or None for the defaults)."""
        if self.external_renderer is None:
            w, h = self.render_size
            self.external_renderer = gl.make_renderer(model, h, w)
        t0 = time.perf_counter()
        self.external_renderer.update_scene(data, camera=camera, scene_option=scene_option)
        img = self.external_renderer.render()
        self.timing["render"] += time.perf_counter() - t0
        return img

    def warp(self, img: np.ndarray) -> np.ndarray:
        """Fisheye-like barrel warp (r_src = r (1 + k r²), k = 0.35 on unit radius)."""
        import cv2

        if self._fisheye_maps is None:
            n = CAMERA_SIZE
            u = (np.arange(n) + 0.5) / n * 2 - 1
            xx, yy = np.meshgrid(u, u)
            r2 = xx ** 2 + yy ** 2
            s = 1.0 / (1.0 + 0.35) * (1 + 0.35 * r2)
            mx = ((xx * s + 1) / 2 * n - 0.5).astype(np.float32)
            my = ((yy * s + 1) / 2 * n - 0.5).astype(np.float32)
            self._fisheye_maps = (mx, my)
        return cv2.remap(img, *self._fisheye_maps, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)

    def close(self) -> None:
        """Release both renderers (their GL contexts); the next image makes new ones."""
        for r in (self.camera_renderer, self.external_renderer):
            if r is not None:
                r.close()
        self.camera_renderer = None
        self.external_renderer = None
