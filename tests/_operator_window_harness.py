"""Run the operator window in a real X server for ``test_operator_window_xvfb.py``, keeping the
last frames it drew in a ring of files so that the test can compare a screenshot with them.

    python tests/_operator_window_harness.py RING_DIR teleop OVERRIDE ...
        experiments/teleop.py with these Hydra overrides (the window opens, then the simulator
        renders: the order teleoperation uses)
    python tests/_operator_window_harness.py RING_DIR window_first SECONDS
        the window shows a frame before the simulator's renderer exists (the other order), then
        shows the simulator's observations for SECONDS

Every frame :class:`~forcediff.hardware.operator_view.OperatorWindow` shows is also written,
after it is on screen, to ``RING_DIR/frame_<seq % RING>.npy`` (atomically) and its sequence
number to ``RING_DIR/seq``.
"""

from __future__ import annotations

import os
import runpy
import sys
import time
from pathlib import Path

import numpy as np

RING = 8
"""Frames kept: more than are drawn while a screenshot is taken (10 per second)."""
REPO = Path(__file__).resolve().parents[1]


def keep_shown_frames(ring_dir: Path) -> None:
    """Wrap ``OperatorWindow.show`` so that each shown frame also lands in the ring."""
    from forcediff.hardware import operator_view

    show = operator_view.OperatorWindow.show
    count = [0]

    def show_and_keep(self, frame):
        show(self, frame)
        seq = count[0]
        count[0] += 1
        tmp = ring_dir / f"tmp_{seq % RING}.npy"
        np.save(tmp, frame)
        os.replace(tmp, ring_dir / f"frame_{seq % RING}.npy")
        (ring_dir / "seq.tmp").write_text(str(seq))
        os.replace(ring_dir / "seq.tmp", ring_dir / "seq")

    operator_view.OperatorWindow.show = show_and_keep


def window_first(seconds: float) -> None:
    from forcediff.hardware.operator_view import OperatorView, OperatorWindow
    from forcediff.sessions.config import SimConfig, build_sim_env

    window = OperatorWindow()
    view = OperatorView(window=window)
    window.show(np.zeros((64, 64, 3), np.uint8))
    env = build_sim_env(SimConfig(sensor_noise=False, realtime=False))
    try:
        obs, _ = env.reset(seed=0)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            view.update(obs, text="window first")
            time.sleep(0.1)
    finally:
        env.close()
        window.close()


def main(argv: list[str]) -> None:
    ring_dir, mode, rest = Path(argv[0]), argv[1], argv[2:]
    keep_shown_frames(ring_dir)
    if mode == "teleop":
        script = REPO / "experiments" / "teleop.py"
        sys.argv = [str(script), *rest]
        runpy.run_path(str(script), run_name="__main__")
    elif mode == "window_first":
        window_first(float(rest[0]))
    else:
        raise SystemExit(f"unknown mode {mode!r} (teleop, window_first)")


if __name__ == "__main__":
    main(sys.argv[1:])
