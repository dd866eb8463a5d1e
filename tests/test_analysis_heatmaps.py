"""Force–motion heatmaps: sample extraction, common bins, exact histogram counts, files."""

import numpy as np
import pytest

from forcediff.analysis.heatmaps import (
    common_edges,
    failed_reaction_counts,
    force_motion_samples,
    histogram,
    plot_force_motion,
)
from forcediff.analysis.reactions import failed_reactions
from forcediff.analysis.synthetic import synthetic_records
from forcediff.safety import F_NET, F_PEAK


def test_samples_drop_the_last_eight_steps_and_pair_force_with_future_motion():
    T = 20
    pos = np.zeros((T, 3))
    pos[:, 0] = 0.001 * np.arange(T)          # 1 mm per step -> 8 mm per window
    ep = {"f_net": np.arange(T, dtype=float), "f_peak": np.zeros(T), "tcp_pos": pos}
    s = force_motion_samples([ep, ep])
    assert len(s["disp"]) == 2 * (T - 8)
    np.testing.assert_allclose(s["disp"], 0.008)
    np.testing.assert_array_equal(s["f_net"][: T - 8], np.arange(T - 8))


def test_histogram_counts_known_samples_and_clips_outliers():
    fe = np.array([0.0, 10.0, 20.0, 30.0])
    de = np.array([0.0, 0.005, 0.01])
    force = [1.0, 1.0, 15.0, 29.9, 30.0, 55.0, -1.0]
    disp = [0.001, 0.007, 0.001, 0.009, 0.002, 0.5, 0.0]
    h = histogram(force, disp, fe, de)
    expected = np.array([[2, 1],    # 1/0.001 and -1 (clipped to 0)/0; 1/0.007
                         [1, 0],    # 15/0.001
                         [1, 2]])   # 30/0.002 (last bin closed); 29.9/0.009; 55/0.5 clipped
    np.testing.assert_array_equal(h, expected)
    assert h.sum() == len(force)


def test_edges_are_shared_and_cover_thresholds_and_all_policies():
    a = {"f_net": np.array([1.0, 50.0]), "f_peak": np.array([0.1]), "disp": np.array([0.02])}
    b = {"f_net": np.array([3.0]), "f_peak": np.array([12.0]), "disp": np.array([0.001])}
    e = common_edges({"a": a, "b": b}, n_force_bins=10, n_disp_bins=5)
    assert e["f_net"][-1] == 50.0 and e["f_peak"][-1] == 12.0 and e["disp"][-1] == 0.02
    e2 = common_edges({"b": b})
    assert e2["f_net"][-1] == pytest.approx(1.5 * F_NET) and e2["f_peak"][-1] == 12.0
    assert len(e["f_net"]) == 11 and len(e["disp"]) == 6


def test_panel_failed_counts_agree_with_the_one_definition():
    recs = synthetic_records("baseline", n=5, stall_prob=0.8, seed=2)
    s = force_motion_samples(recs)
    c = failed_reaction_counts(s)
    reps = [failed_reactions(r.f_net, r.f_peak, r.tcp_pos) for r in recs]
    assert c["f_net"] == sum(r.net for r in reps) and c["f_peak"] == sum(r.peak for r in reps)
    assert c["f_net"] + c["f_peak"] > 0


def test_heatmap_figure_has_same_axes_for_every_policy_and_threshold_lines(tmp_path):
    import matplotlib.pyplot as plt

    samples = {p: force_motion_samples(synthetic_records(p, n=3, stall_prob=sp, seed=i))
               for i, (p, sp) in enumerate([("wrench_tactile", 0.1), ("baseline", 0.9), ("tactile", 0.4)])}
    fig = plot_force_motion(samples, tmp_path / "heatmaps")
    assert (tmp_path / "heatmaps.png").stat().st_size > 10_000 and (tmp_path / "heatmaps.pdf").exists()
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert len(axes) == 6
    net_axes, peak_axes = axes[0::2], axes[1::2]
    assert len({ax.get_xlim() for ax in net_axes}) == 1 and len({ax.get_ylim() for ax in axes}) == 1
    assert len({ax.get_xlim() for ax in peak_axes}) == 1
    for ax, thr in [(net_axes[0], F_NET), (peak_axes[0], F_PEAK)]:
        dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
        assert dashed and dashed[0].get_xdata()[0] == thr
    # the paper's order whatever the input order
    assert [ax.get_title().split(":")[0][3:] for ax in net_axes] == ["baseline", "tactile", "wrench_tactile"]
    plt.close(fig)
