"""What the figures and video frames show: the influence plot's y axis follows the bars (the
noise floor off scale is written, not drawn), an outcome panel without successes says so, and
video frames carry labels, the episode time, the outcome and a readable tactile panel."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest

from forcediff.analysis.episode_frames import (
    FRAME_HEADER_PX,
    LABEL_PX,
    OUTCOME_RGB,
    TAXEL_GRID,
    compose_frame,
    outcome_frame,
    tactile_panel,
)
from forcediff.analysis.influence import InfluenceReport, plot_influence
from forcediff.analysis.tables import plot_outcomes
from forcediff.schema import AXIS_Z, LEFT

MODS = ("camera", "tactile", "wrench")


def _report(name: str, bars: tuple[float, ...], floor: float) -> InfluenceReport:
    effects = {k: {"shuffle": {"pos_mm": v, "yaw_deg": 0.0, "grip": 0.0, "ratio": v / floor}}
               for k, v in zip(MODS, bars)}
    return InfluenceReport(policy=name, n=8, noise={"pos_mm": floor, "yaw_deg": 0.0, "grip": 0.0},
                           effects=effects, masked=[])


def test_influence_axis_shows_the_bars_and_names_an_off_scale_noise_floor(tmp_path):
    fig = plot_influence({"baseline": _report("baseline", (1.0, 2.0, 8.0), 1200.0),
                          "wrench": _report("wrench", (0.5, 4.0, 2.0), 3.0)}, tmp_path / "infl")
    a, b = fig.axes
    assert a.get_yscale() == "log"
    assert a.get_ylim() == pytest.approx((0.25, 16.0))         # half the smallest bar, twice the largest
    assert [t.get_text() for t in a.texts] == ["1.00", "2.00", "8.00", "noise floor 1200 mm (off scale)"]
    assert not a.lines                                           # no dashed line far above the axis
    assert [ln.get_ydata()[0] for ln in b.lines] == [3.0]
    assert [t.get_text() for t in b.texts] == ["0.50", "4.00", "2.00"]
    assert (tmp_path / "infl.png").stat().st_size > 5000
    plt.close(fig)
    blind = _report("baseline", (5.0, 0.0, 0.0), 3.0)
    blind.masked = ["tactile", "wrench"]
    fig = plot_influence({"baseline": blind})
    assert [t.get_text() for t in fig.axes[0].texts] == ["5.00", "masked", "masked"]
    plt.close(fig)


def _summary(success: int, n: int = 10) -> dict:
    t = 30.0 if success else math.nan
    return {"n": n, "success": success, "timeout": n - success, "excessive_force": 0,
            "success_time_mean": t, "success_time_sem": 2.0 if success else math.nan, "failed_reactions": 0}


def test_outcome_panel_without_successes_says_so(tmp_path):
    fig = plot_outcomes({"baseline": _summary(0), "wrench": _summary(0)}, tmp_path / "none")
    texts = [t.get_text() for t in fig.axes[1].texts]
    assert texts.count("no success") == 2 and "no successful episodes:\nno success time to show" in texts
    plt.close(fig)
    fig = plot_outcomes({"baseline": _summary(0), "wrench": _summary(4)}, tmp_path / "some")
    assert [t.get_text() for t in fig.axes[1].texts] == ["no success", " 4"]   # the count beside the bar
    plt.close(fig)


def test_outcome_figure_s_policy_names_do_not_overlap(tmp_path):
    """The study's six long policy names stay apart on both panels' axes."""
    names = ("baseline", "wrench", "tactile", "wrench_tactile", "operator", "oracle")
    fig = plot_outcomes({n: _summary(i) for i, n in enumerate(names)}, tmp_path / "six")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        labels = ax.get_xticklabels() if ax is fig.axes[0] else ax.get_yticklabels()
        boxes = [t.get_window_extent(renderer) for t in labels]
        assert [t.get_text() for t in labels] == list(names)
        if ax is fig.axes[0]:   # side by side, at least 3 px apart
            gaps = [b.x0 - a.x1 for a, b in zip(boxes, boxes[1:])]
        else:                   # one above the other (the first on top)
            gaps = [a.y0 - b.y1 for a, b in zip(boxes, boxes[1:])]
        assert min(gaps) >= 3, (ax.get_title(), gaps)
    plt.close(fig)


def test_video_frame_layout_time_and_outcome():
    ext = np.full((256, 320, 3), 200, np.uint8)
    cam = np.full((96, 96, 3), 50, np.uint8)
    forces = np.zeros((2, 49, 3))
    frame = compose_frame([("external view", ext), ("eye-in-hand camera", cam),
                           ("tactile: normal force", tactile_panel(forces, 256))], 12.3, 123,
                          title="wrench", height=256)
    assert frame.shape[0] == FRAME_HEADER_PX + LABEL_PX + 256 and frame.dtype == np.uint8
    body = frame[FRAME_HEADER_PX + LABEL_PX:]
    assert (body[:, :320] == 200).all() and (body[:, 320:576] == 50).all()   # 320 + 256 wide panels
    assert frame[:FRAME_HEADER_PX].max() == 255                             # the time is written
    end = outcome_frame(frame, "excessive_force", None)
    assert tuple(end[2, -2]) == OUTCOME_RGB["excessive_force"]
    assert (end[FRAME_HEADER_PX:] == frame[FRAME_HEADER_PX:]).all()


def test_tactile_panel_shows_where_a_pad_is_pressed():
    forces = np.zeros((2, 49, 3))
    forces[LEFT, 0, AXIS_Z] = -5.0                # full-scale compression, left pad, taxel 0
    panel = tactile_panel(forces, 256)
    side = int(0.42 * 256) // TAXEL_GRID * TAXEL_GRID
    cell = side // TAXEL_GRID
    left = panel[18:18 + side, 8:8 + side]
    assert left[cell // 2, cell // 2].sum() > 3 * 200          # top-left taxel: bright end of the scale
    assert left[-cell // 2, -cell // 2].sum() < 3 * 40         # an untouched taxel: dark
    right = panel[18:18 + side, side + 16 + 8:2 * (side + 16) - 8]
    assert right.max() < 40
