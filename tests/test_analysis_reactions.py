"""The one failed-reaction definition on constructed traces with known answers."""

import numpy as np
import pytest

from forcediff.analysis.reactions import (
    MIN_REACTION_DISPLACEMENT,
    REACTION_STEPS,
    count_failed_reactions,
    displacement_next,
    failed_reactions,
    total_failed_reactions,
)
from forcediff.safety import F_NET, F_PEAK


def _trace(T=30):
    """Stationary for steps 0..15, then 1 cm per step along x."""
    pos = np.zeros((T, 3))
    for t in range(16, T):
        pos[t, 0] = 0.01 * (t - 15)
    return np.zeros(T), np.zeros(T), pos


def test_reaction_window_is_eight_steps_and_half_a_centimetre():
    assert REACTION_STEPS == 8
    assert MIN_REACTION_DISPLACEMENT == pytest.approx(0.005)


def test_displacement_next_known_values_and_unjudged_tail():
    _, _, pos = _trace(30)
    d = displacement_next(pos)
    assert np.all(np.isnan(d[-8:])) and np.all(np.isfinite(d[:-8]))
    assert d[0] == 0.0 and d[7] == 0.0          # positions 7 and 15 both 0
    assert d[8] == pytest.approx(0.01)          # position 16 is 1 cm
    assert d[16] == pytest.approx(0.08)         # 8 steps of 1 cm
    # a (T, 7) pose trace gives the same
    pose = np.concatenate([pos, np.tile([0, 0, 0, 1.0], (30, 1))], axis=1)
    np.testing.assert_array_equal(displacement_next(pose), d)


def test_failed_reactions_counts_exactly_the_constructed_events():
    f_net, f_peak, pos = _trace(30)
    f_net[2] = F_NET + 1.0        # stationary -> failed (net)
    f_net[3] = F_NET + 1.0        # stationary, over both -> one failed step, counted in net and peak
    f_peak[3] = F_PEAK + 1.0
    f_peak[5] = F_PEAK + 0.1      # stationary -> failed (peak)
    f_net[7] = F_NET              # exactly at the threshold: not "above"
    f_net[14] = F_NET * 2         # moving -> a reaction
    f_net[25] = F_NET * 2         # stationary? no: last 8 steps (22..29) are never judged
    pos[23:, :] = pos[22]         # make the tail stationary to prove it is not judged
    rep = failed_reactions(f_net, f_peak, pos)
    assert np.flatnonzero(rep.mask).tolist() == [2, 3, 5]
    assert (rep.count, rep.net, rep.peak, rep.judged) == (3, 2, 2, 22)
    assert count_failed_reactions(f_net, f_peak, pos) == 3


def test_displacement_threshold_separates_slow_from_reacting_motion():
    T = 20
    f_net = np.full(T, F_NET + 5)
    f_peak = np.zeros(T)
    for per_window, expected in ((0.004, 12), (0.006, 0)):   # m moved per 8 steps
        pos = np.zeros((T, 3))
        pos[:, 1] = per_window * np.arange(T) / 8
        assert failed_reactions(f_net, f_peak, pos).count == expected


def test_out_and_back_within_the_window_is_a_failed_reaction():
    T, f_peak = 20, np.zeros(20)
    # out 2 cm and back within the window: net displacement 0 -> a failed reaction
    pos2 = np.zeros((T, 3))
    pos2[1:8, 0] = 0.02
    assert failed_reactions(np.r_[F_NET + 1, np.zeros(T - 1)], f_peak, pos2).count == 1


def test_episode_shorter_than_the_window_judges_nothing():
    rep = failed_reactions([100.0] * 5, [100.0] * 5, np.zeros((5, 3)))
    assert rep.count == 0 and rep.judged == 0


def test_bad_traces_name_the_key():
    with pytest.raises(ValueError, match="tcp_pos"):
        failed_reactions(np.zeros(5), np.zeros(5), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="lengths differ"):
        failed_reactions(np.zeros(5), np.zeros(4), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="f_net"):
        failed_reactions(np.zeros((5, 2)), np.zeros(5), np.zeros((5, 3)))


def test_total_over_episodes_accepts_dicts_and_records():
    from forcediff.analysis.synthetic import synthetic_records

    recs = synthetic_records("baseline", n=4, stall_prob=1.0)
    dicts = [{"f_net": r.f_net, "f_peak": r.f_peak, "tcp_pos": r.tcp_pos} for r in recs]
    expected = sum(count_failed_reactions(r.f_net, r.f_peak, r.tcp_pos) for r in recs)
    assert total_failed_reactions(recs) == total_failed_reactions(dicts) == expected > 0
