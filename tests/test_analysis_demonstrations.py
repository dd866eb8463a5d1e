"""The demonstrations' force statistics: traces read from a real replay buffer on disk, and
counts of force events, reactions and failed reactions on constructed episodes."""

import numpy as np
import pytest

from forcediff.analysis.demonstrations import counted, demonstration_stats, demonstration_traces, implication
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.synthetic import synthetic_episode
from forcediff.safety import F_NET, F_PEAK


def _episode(T: int, seed: int, net_at=(), peak_at=(), still_from=None) -> dict:
    """A quiet episode (no contact) moving 2 mm per step along x; net force 1.5 F_net at
    ``net_at``, peak taxel force 1.5 F_peak at ``peak_at``; the TCP stops at ``still_from``."""
    ep = synthetic_episode(T, seed)
    ep["wrench"][:] = 0.0
    ep["tactile"][:] = 0.0
    for t in net_at:
        ep["wrench"][t, 0] = 1.5 * F_NET
    for t in peak_at:
        ep["tactile"][t, 0, 3, 2] = 1.5 * F_PEAK
    x = 0.002 * np.arange(T)
    if still_from is not None:
        x[still_from:] = x[still_from]
    ep["tcp_pose"][:, 0:3] = np.stack([x, np.zeros(T), np.full(T, 0.06)], axis=1)
    return ep


@pytest.fixture()
def buffer(tmp_path):
    buf = ReplayBuffer.create(tmp_path / "demos.zarr")
    buf.add_episode(_episode(40, 0), {"outcome": "success"})  # quiet
    buf.add_episode(_episode(40, 1, net_at=[10], peak_at=[20]), {"outcome": "success"})  # reacts (moves on)
    buf.add_episode(
        _episode(40, 2, net_at=[15, 16], still_from=12), {"outcome": "success"}
    )  # stalls: 2 failed
    yield buf
    buf.close()


def test_traces_are_the_evaluation_forces_of_the_recorded_observations(buffer):
    tr = demonstration_traces(buffer, [1])[0]
    assert tr["f_net"].shape == (40,) and tr["tcp_pos"].shape == (40, 3)
    assert tr["f_net"][10] == pytest.approx(1.5 * F_NET) and tr["f_net"][11] == 0.0
    assert tr["f_peak"][20] == pytest.approx(1.5 * F_PEAK) and tr["f_peak"][10] == 0.0


def test_stats_count_force_events_reactions_and_failed_reactions(buffer):
    s = demonstration_stats(demonstration_traces(buffer, range(3)))
    assert (s.n_episodes, s.steps, s.judged_steps) == (3, 120, 3 * 32)
    assert (s.over_net, s.over_peak) == (3, 1)
    assert (s.reacted, s.failed_reactions, s.failed_reactions_net, s.failed_reactions_peak) == (2, 2, 2, 0)
    assert s.episodes_with_force_event == 2 and s.max_f_net == pytest.approx(1.5 * F_NET)
    assert "contain force-dependent behaviour" in implication(s)


def test_implication_of_demonstrations_without_force_events(buffer):
    s = demonstration_stats(demonstration_traces(buffer, [0]))
    assert s.over_net == s.over_peak == s.failed_reactions == 0
    assert implication(s).startswith("No demonstration step exceeds F_net = 26 N")


def test_a_buffer_without_force_keys_is_named(tmp_path):
    buf = ReplayBuffer.create(tmp_path / "b.zarr", keys=["camera", "tcp_pose", "action"])
    with pytest.raises(KeyError, match="lacks \\['wrench', 'tactile'\\]"):
        demonstration_traces(buf, [0])
    buf.close()


def test_counts_of_one_read_in_the_singular(tmp_path):
    buf = ReplayBuffer.create(tmp_path / "one.zarr")
    buf.add_episode(_episode(40, 3, net_at=[15], still_from=12), {"outcome": "success"})
    s = demonstration_stats(demonstration_traces(buf, [0]))
    buf.close()
    assert (s.reacted, s.failed_reactions) == (0, 1)
    assert "0 followed by a reaction, 1 failed reaction)" in implication(s)
    assert counted(2, "was", "were") == "2 were" and counted(0, "was", "were") == "0 were"
