"""SequenceSampler against a brute-force per-window loop; split; BatchSampler resume/sharding."""

import numpy as np
import pytest

from forcediff.data.sampler import BatchSampler, SequenceSampler, split_episodes, windows_per_episode


def _brute_force(lengths, horizon, n_obs, n_act, data, mask=None, pad_after=None):
    """Reference: every window by explicit loops and clamping, per Diffusion Policy."""
    out = []
    start = 0
    pad = n_act - 1 if pad_after is None else pad_after
    for e, L in enumerate(lengths):
        if mask is None or mask[e]:
            for t0 in range(-(n_obs - 1), L - horizon + pad + 1):
                w = {}
                for k, v in data.items():
                    T = horizon if k == "action" else n_obs
                    w[k] = np.stack([v[start + min(max(t0 + j, 0), L - 1)] for j in range(T)])
                out.append(w)
        start += L
    return out


@pytest.mark.parametrize("horizon, n_obs, n_act", [(16, 2, 8), (10, 3, 4), (8, 1, 8)])
def test_windows_match_brute_force(horizon, n_obs, n_act):
    rng = np.random.default_rng(0)
    lengths = [30, 9, 16, 3, 25]  # includes an episode too short for any window
    n = sum(lengths)
    data = {"action": rng.normal(size=(n, 8)), "camera": rng.integers(0, 255, (n, 4, 4, 3)),
            "wrench": np.arange(n * 6).reshape(n, 6)}
    mask = np.array([True, True, False, True, True])
    for m in (None, mask):
        s = SequenceSampler(np.cumsum(lengths), horizon, n_obs, n_act, episode_mask=m)
        ref = _brute_force(lengths, horizon, n_obs, n_act, data, m)
        assert len(s) == len(ref)
        batch = s.sample_batch(np.arange(len(s)), data)
        assert batch["action"].shape == (len(s), horizon, 8)
        assert batch["camera"].shape == (len(s), n_obs, 4, 4, 3)
        for i, w in enumerate(ref):
            for k in data:
                np.testing.assert_array_equal(batch[k][i], w[k])
        one = s.sample_sequence(len(s) - 1, data)
        np.testing.assert_array_equal(one["wrench"], ref[-1]["wrench"])


def test_padding_is_edge_repetition_of_the_paper_geometry():
    L = 20
    step = np.arange(L, dtype=float)[:, None]  # value = step index
    s = SequenceSampler([L])  # 16, 2, 8
    assert (s.pad_before, s.pad_after) == (1, 7)
    assert len(s) == L - 16 + 1 + 1 + 7  # = L - 7 windows
    first = s.sample_sequence(0, {"action": step, "tcp_pose": step})
    np.testing.assert_array_equal(first["tcp_pose"].ravel(), [0, 0])  # one repeated before
    np.testing.assert_array_equal(first["action"].ravel(), [0] + list(range(15)))
    last = s.sample_sequence(len(s) - 1, {"action": step, "tcp_pose": step})
    np.testing.assert_array_equal(last["tcp_pose"].ravel(), [11, 12])
    np.testing.assert_array_equal(last["action"].ravel(), list(range(11, 20)) + [19] * 7)


@pytest.mark.parametrize("horizon, n_obs, n_act, pad", [(16, 2, 8, 14), (10, 3, 4, 0), (8, 1, 8, 5)])
def test_pad_after_windows_match_brute_force(horizon, n_obs, n_act, pad):
    rng = np.random.default_rng(1)
    lengths = [30, 9, 16, 3, 25]
    n = sum(lengths)
    data = {"action": rng.normal(size=(n, 8)), "wrench": np.arange(n * 6).reshape(n, 6)}
    s = SequenceSampler(np.cumsum(lengths), horizon, n_obs, n_act, pad_after=pad)
    ref = _brute_force(lengths, horizon, n_obs, n_act, data, pad_after=pad)
    assert len(s) == len(ref) == windows_per_episode(lengths, horizon, n_obs, n_act, pad).sum()
    batch = s.sample_batch(np.arange(len(s)), data)
    for i, w in enumerate(ref):
        for k in data:
            np.testing.assert_array_equal(batch[k][i], w[k])


def test_largest_pad_after_makes_the_last_step_a_current_frame():
    """pad_after = horizon - n_obs_steps: the last window's current frame is the episode's last
    step and its actions are the last one repeated; with the default the last step is only the
    last executed action of one window."""
    L = 20
    step = np.arange(L, dtype=float)[:, None]
    default, full = SequenceSampler([L]), SequenceSampler([L], pad_after=14)
    assert len(full) == L and len(default) == L - 7
    last = full.sample_sequence(len(full) - 1, {"action": step, "tcp_pose": step})
    np.testing.assert_array_equal(last["tcp_pose"].ravel(), [18, 19])
    np.testing.assert_array_equal(last["action"].ravel(), [18, 19] + [19] * 14)
    executed = default.sample_batch(np.arange(len(default)), {"action": step})["action"][:, 1:9, 0]
    assert np.sum(executed == L - 1) == 1
    for bad in (15, -1, 2.5):
        with pytest.raises(ValueError, match="pad_after"):
            SequenceSampler([L], pad_after=bad)


def test_impossible_geometry_rejected():
    with pytest.raises(ValueError, match="impossible window"):
        SequenceSampler([20], horizon=8, n_obs_steps=2, n_action_steps=8)


def test_split_is_episode_level_seeded_and_disjoint():
    tr, va = split_episodes(100, 0.1, seed=3)
    assert va.sum() == 10 and not np.any(tr & va) and np.all(tr | va)
    tr2, va2 = split_episodes(100, 0.1, seed=3)
    np.testing.assert_array_equal(va, va2)
    assert not np.array_equal(va, split_episodes(100, 0.1, seed=4)[1])
    assert split_episodes(5, 0.01)[1].sum() == 1  # at least one when asked
    assert split_episodes(5, 0.0)[1].sum() == 0
    # windows of train and val samplers come from disjoint episodes
    ends = np.cumsum(np.full(100, 20))
    t_rows = SequenceSampler(ends, episode_mask=tr).indices[:, 0]
    v_rows = SequenceSampler(ends, episode_mask=va).indices[:, 0]
    assert not set(t_rows) & set(v_rows)


def test_batch_sampler_covers_each_sample_once_per_epoch_and_reshuffles():
    bs = BatchSampler(103, 10, shuffle=True, seed=1)
    e0 = np.concatenate(list(bs))
    e1 = np.concatenate(list(bs))
    assert sorted(e0) == list(range(103)) and sorted(e1) == list(range(103))
    assert not np.array_equal(e0, e1) and bs.epoch == 2
    assert len(bs) == 11
    bs = BatchSampler(103, 10, shuffle=False, drop_last=True)
    got = list(bs)
    assert len(got) == len(bs) == 10 and all(len(b) == 10 for b in got)
    np.testing.assert_array_equal(np.concatenate(got), np.arange(100))


def test_batch_sampler_resumes_exactly_mid_epoch():
    ref = BatchSampler(57, 8, seed=5)
    want = [b for _ in range(3) for b in ref]  # 3 epochs
    bs = BatchSampler(57, 8, seed=5)
    got = list(bs)  # epoch 0
    it = iter(bs)
    got += [next(it) for _ in range(3)]  # 3 batches into epoch 1
    state = bs.state_dict()
    assert (state["epoch"], state["position"]) == (1, 3)
    fresh = BatchSampler(57, 8, seed=5)
    fresh.load_state_dict(state)
    got += list(fresh) + list(fresh)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="batch_size"):
        BatchSampler(57, 4, seed=5).load_state_dict(state)


@pytest.mark.parametrize("drop_last", [False, True])
def test_batch_sampler_shards_ranks_disjointly_with_equal_counts(drop_last):
    n, w = 50, 3
    shards = [BatchSampler(n, 4, seed=2, drop_last=drop_last, rank=r, world_size=w) for r in range(w)]
    per = [np.concatenate(list(s)) for s in shards]
    assert len({len(list(s.batches())) for s in shards}) == 1
    assert all(len(s) == len(s.batches()) for s in shards)
    allidx = np.concatenate(per)
    if drop_last:
        assert len(set(allidx)) == len(allidx)  # disjoint
    else:
        assert set(allidx) == set(range(n))  # complete (wrap-padded to a multiple of w)
        assert len(allidx) == 51
