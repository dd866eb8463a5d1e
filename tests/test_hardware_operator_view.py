"""Operator view composition (paper Fig. 5) and the pygame window (SDL dummy driver)."""

from __future__ import annotations

import os

import numpy as np

from forcediff.hardware.operator_view import (
    GRASP_COLOUR,
    IDLE_COLOUR,
    WINDOW_SDL_HINTS,
    OperatorView,
    OperatorWindow,
    compose_operator_frame,
    layout,
)
from forcediff.safety import F_NET, F_PEAK
from forcediff.tactile import excessive_force_image, tactile_image


def _region(frame, L, name):
    y, x, h, w = L[name]
    return frame[y:y + h, x:x + w]


def _obs(rng, net=0.0, kpa=0.0):
    tactile = np.zeros((2, 49, 3), np.float32)
    tactile[0, 3] = (0.5, -0.5, -4.0)
    tactile[1, 40] = (0.0, 0.8, -1.0)
    return {"camera": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8), "tactile": tactile,
            "wrench": np.array([net, 0, 0, 0, 0, 0], np.float32), "pressure": np.array([kpa], np.float32)}


def test_frame_holds_camera_tactile_blocks_force_image_and_pressure_state():
    rng = np.random.default_rng(0)
    o = _obs(rng)
    f = compose_operator_frame(o["camera"], o["tactile"], -20.0, 1.0, 25.0, 2.0)
    L = layout(3)
    assert f.shape == (*L["size"][:2], 3) and f.dtype == np.uint8
    np.testing.assert_array_equal(_region(f, L, "camera"), np.kron(o["camera"], np.ones((3, 3, 1), np.uint8)))
    timg = tactile_image(o["tactile"])
    block = np.ones((16, 16, 1), np.uint8)
    np.testing.assert_array_equal(_region(f, L, "tactile_left"), np.kron(timg[:10], block))
    np.testing.assert_array_equal(_region(f, L, "tactile_right"), np.kron(timg[10:], block))
    fy, fx, fh, fw = L["force"]
    np.testing.assert_array_equal(_region(f, L, "force"), excessive_force_image(1.0, 25.0, 2.0, fh, fw))
    # 25 N > 0.8 x 26 N: the centre third is red
    assert tuple(_region(f, L, "force")[fh // 2, fw // 2]) == (255, 0, 0)
    assert tuple(_region(f, L, "pressure")[2, 2]) == GRASP_COLOUR  # -20 kPa < -6.9 kPa: grasp
    f2 = compose_operator_frame(o["camera"], o["tactile"], -3.0, 0, 0, 0)
    assert tuple(_region(f2, L, "pressure")[2, 2]) == IDLE_COLOUR


def test_view_averages_forces_over_the_reaction_window_like_the_monitor():
    rng = np.random.default_rng(1)
    view = OperatorView()
    L = layout(3)
    fy, fx, fh, fw = L["force"]
    # one sample of 0.9 x F_NET averaged over 8 -> grey, not red
    f = view.update(_obs(rng, net=0.9 * F_NET))
    centre = tuple(_region(f, L, "force")[fh // 2, fw // 2])
    assert centre != (255, 0, 0) and centre[0] == centre[1] == centre[2]
    for _ in range(7):
        f = view.update(_obs(rng, net=0.9 * F_NET))
    assert tuple(_region(f, L, "force")[fh // 2, fw // 2]) == (255, 0, 0)
    # the left sensor's peak (‖(0.5,-0.5,-4)‖ = 4.06 N < 0.8 x 6 N) stays grey
    left = _region(f, L, "force")[fh // 2, 5]
    expected = int(np.linalg.norm([0.5, -0.5, -4.0]) / (0.8 * F_PEAK) * 255)
    assert tuple(left) == (expected,) * 3


def test_window_shows_the_frame_headless():
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    rng = np.random.default_rng(2)
    win = OperatorWindow()
    try:
        view = OperatorView(window=win)
        frame = view.update(_obs(rng), text="seed 1000003")
        np.testing.assert_array_equal(win.pixels(), frame)
        import pygame

        pygame.event.post(pygame.event.Event(pygame.QUIT))
        win.poll()
        assert win.closed
    finally:
        win.close()


def test_window_opens_with_a_software_framebuffer_unless_the_environment_chooses(monkeypatch):
    """The hint that keeps SDL from giving the window an OpenGL context (which clashes with
    MuJoCo's renderer on a real X server: tests/test_operator_window_xvfb.py) is in the
    environment before the display starts; a value the user set there is kept."""
    import pygame

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    assert WINDOW_SDL_HINTS == {"SDL_FRAMEBUFFER_ACCELERATION": "0"}
    seen, display_init = {}, pygame.display.init

    def init():   # what SDL finds in the environment when the display starts
        seen["hint"] = os.environ.get("SDL_FRAMEBUFFER_ACCELERATION")
        display_init()

    monkeypatch.setattr(pygame.display, "init", init)
    for chosen in (None, "software"):
        if chosen is None:
            monkeypatch.delenv("SDL_FRAMEBUFFER_ACCELERATION", raising=False)
        else:
            monkeypatch.setenv("SDL_FRAMEBUFFER_ACCELERATION", chosen)
        win = OperatorWindow()
        try:
            frame = compose_operator_frame(np.full((128, 128, 3), 77, np.uint8), np.zeros((2, 49, 3)),
                                           0.0, 0.0, 0.0, 0.0)
            win.show(frame)
            np.testing.assert_array_equal(win.pixels(), frame)
        finally:
            win.close()
        assert seen["hint"] == (chosen or "0")
