"""The operator window in a real X server (Xvfb with Mesa), beside MuJoCo's offscreen renderer
in the same process: ``experiments/teleop.py robot=sim input=keyboard`` opens, shows the
composed frame (a screenshot of the window equals a frame the operator view composed), and W
pressed on the X keyboard moves the arm; the other order (window first, renderer after) works
too. Slow: each run starts the simulator in a subprocess.

Needs Xvfb, xdotool and xwd (Debian: ``apt-get install -y xvfb xdotool x11-apps``); skipped
without them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
HARNESS = Path(__file__).resolve().parent / "_operator_window_harness.py"
TITLE = "forcediff operator view"
START_TIMEOUT_S = 180.0
"""Seconds for the subprocess to open its window (imports and the simulator; a loaded machine)."""

needs_x = pytest.mark.skipif(not all(shutil.which(t) for t in ("Xvfb", "xdotool", "xwd")),
                             reason="needs Xvfb, xdotool and xwd (apt-get install -y xvfb xdotool x11-apps)")


@pytest.fixture()
def display():
    """A fresh Xvfb server (24-bit, Mesa's GLX); yields its DISPLAY string."""
    read, write = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", "1280x1024x24",
                               "-nolisten", "tcp"], pass_fds=(write,), stderr=subprocess.DEVNULL)
    os.close(write)
    with os.fdopen(read) as f:
        number = f.readline().strip()
    try:
        yield f":{number}"
    finally:
        server.terminate()
        server.wait(timeout=30)


def read_xwd(data: bytes) -> np.ndarray:
    """An ``xwd`` dump of a 24/32-bit TrueColor window -> (H, W, 3) uint8 RGB."""
    head = np.frombuffer(data[:100], ">u4")
    header_size, width, height = int(head[0]), int(head[4]), int(head[5])
    byte_order, bits_per_pixel, bytes_per_line = int(head[7]), int(head[11]), int(head[12])
    masks, ncolors = [int(m) for m in head[14:17]], int(head[19])
    assert bits_per_pixel == 32, f"xwd: {bits_per_pixel} bits per pixel"
    raw = np.frombuffer(data, np.uint8, count=height * bytes_per_line, offset=header_size + 12 * ncolors)
    px = raw.reshape(height, bytes_per_line)[:, :4 * width].copy()
    px = px.view("<u4" if byte_order == 0 else ">u4")
    shifts = [(m & -m).bit_length() - 1 for m in masks]
    return np.stack([(px & m) >> s for m, s in zip(masks, shifts)], axis=-1).astype(np.uint8)


def _x(env: dict, *args: str, timeout: float = 30.0) -> str:
    return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True, check=True,
                          timeout=timeout).stdout.strip()


def _start(ring: Path, mode_args: list[str], display: str,
           mujoco_gl: str | None) -> tuple[subprocess.Popen, dict]:
    """Start the harness in ``ring`` with ``mode_args`` on ``display``; (process, its env)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("SDL_VIDEODRIVER", "SDL_FRAMEBUFFER_ACCELERATION", "MUJOCO_GL")}
    env |= {"DISPLAY": display, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    if mujoco_gl:
        env["MUJOCO_GL"] = mujoco_gl
    log = open(ring / "log.txt", "w")
    proc = subprocess.Popen([sys.executable, str(HARNESS), str(ring), *mode_args], env=env, cwd=ring,
                            stdout=log, stderr=subprocess.STDOUT)
    return proc, env


def _log(ring: Path) -> str:
    return (ring / "log.txt").read_text()[-3000:]


def _window(proc: subprocess.Popen, ring: Path, env: dict) -> str:
    """The id of the subprocess's window (found by its ``_NET_WM_PID``, titled :data:`TITLE`)
    once it has shown a frame; fails with the log if the subprocess ends first."""
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            pytest.fail(f"exited {proc.returncode} before its window showed a frame:\n{_log(ring)}")
        if (ring / "seq").exists():
            found = subprocess.run(["xdotool", "search", "--pid", str(proc.pid)], env=env,
                                   capture_output=True, text=True).stdout.split()
            titled = [w for w in found if _x(env, "getwindowname", w) == TITLE]
            if titled:
                return titled[0]
        time.sleep(0.5)
    pytest.fail(f"no operator window within {START_TIMEOUT_S:.0f} s:\n{_log(ring)}")


def _screenshot_matches_a_shown_frame(window: str, ring: Path, env: dict) -> np.ndarray:
    """A screenshot of ``window`` that equals one of the frames the view composed and showed
    around it (tried a few times: a frame may be replaced while it is read)."""
    for _ in range(5):
        dump = subprocess.run(["xwd", "-silent", "-id", window], env=env, capture_output=True,
                              check=True, timeout=30).stdout
        shot = read_xwd(dump)
        frames = [np.load(p) for p in sorted(ring.glob("frame_*.npy"))]
        if any(f.shape == shot.shape and np.array_equal(f, shot) for f in frames):
            return shot
        time.sleep(0.2)
    raise AssertionError(f"the screenshot {shot.shape} equals none of the {len(frames)} frames "
                         f"last shown ({[f.shape for f in frames][:2]})")


def _assert_panels(shot: np.ndarray) -> None:
    """The screenshot holds the composed layout: a camera image (not one colour), two tactile
    blocks of the 20x5 image at the no-contact colour (0, 127, 127) and the force and suction bars."""
    from forcediff.hardware.operator_view import IDLE_COLOUR, layout

    L = layout(3)
    assert shot.shape[:2] == L["size"][:2]

    def region(name):
        y, x, h, w = L[name]
        return shot[y:y + h, x:x + w]

    assert region("camera").reshape(-1, 3).std(axis=0).max() > 5.0
    for side in ("tactile_left", "tactile_right"):
        assert (region(side).reshape(-1, 3) == (0, 127, 127)).all(axis=1).mean() > 0.9
    assert (region("force").reshape(-1, 3) == 0).all(axis=1).mean() > 0.9   # no force: black
    assert (region("pressure").reshape(-1, 3) == IDLE_COLOUR).all(axis=1).mean() > 0.5


@needs_x
@pytest.mark.parametrize("mujoco_gl", ["egl", None], ids=["MUJOCO_GL=egl", "MUJOCO_GL-unset"])
def test_teleop_window_shows_the_composed_frame_and_w_moves_the_arm(tmp_path, display, mujoco_gl):
    out = tmp_path / "demos.zarr"
    proc, env = _start(tmp_path, ["teleop", "robot=sim", "input=keyboard", f"out={out}", "n_demos=1",
                                  "max_attempts=1", "max_steps=300", "keep=no_excessive_force",
                                  "sim.sensor_noise=false",
                                  f"hydra.run.dir={tmp_path / 'hydra'}"], display, mujoco_gl)
    try:
        window = _window(proc, tmp_path, env)
        _x(env, "windowfocus", "--sync", window)
        time.sleep(1.0)                       # a second at rest
        _assert_panels(_screenshot_matches_a_shown_frame(window, tmp_path, env))
        _x(env, "keydown", "w")
        time.sleep(1.5)
        _x(env, "keyup", "w")
        _screenshot_matches_a_shown_frame(window, tmp_path, env)
        _x(env, "key", "Return")              # done: kept (keep=no_excessive_force)
        assert proc.wait(timeout=120) == 0, _log(tmp_path)
    finally:
        if proc.poll() is None:
            proc.kill()
    from forcediff.data.replay_buffer import ReplayBuffer

    with ReplayBuffer.open(out) as buf:
        assert buf.n_episodes == 1
        x = buf.get_episode(0, keys=["tcp_pose"])["tcp_pose"][:, 0]
    assert x[-1] - x[0] > 0.03, f"W held 1.5 s moved the TCP by {x[-1] - x[0]:.3f} m along x"


@needs_x
def test_window_opened_before_the_renderer_shows_the_simulator(tmp_path, display):
    proc, env = _start(tmp_path, ["window_first", "20"], display, "egl")
    try:
        window = _window(proc, tmp_path, env)
        deadline = time.monotonic() + START_TIMEOUT_S   # until the simulator's frames replace the first
        while int((tmp_path / "seq").read_text()) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert proc.poll() is None, f"exited {proc.returncode} once its renderer started:\n{_log(tmp_path)}"
        _assert_panels(_screenshot_matches_a_shown_frame(window, tmp_path, env))
        assert proc.wait(timeout=120) == 0, _log(tmp_path)
    finally:
        if proc.poll() is None:
            proc.kill()
