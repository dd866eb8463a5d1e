"""SequenceDataset / BatchLoader / StreamingLoader: raw schema tensors, every path identical."""

import numpy as np
import pytest
import torch

from forcediff.data.dataset import SequenceDataset, StreamingLoader
from forcediff.data.synthetic import make_synthetic_buffer
from forcediff.schema import ALL_FIELDS

CHUNKS = {"camera": 8, "tactile": 16, "wrench": 16, "tcp_pose": 16, "pressure": 16, "action": 16}


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    buf = make_synthetic_buffer(tmp_path_factory.mktemp("ds") / "b.zarr", 7, (12, 40), seed=3,
                                chunk_steps=CHUNKS)
    buf.close()
    return buf.path


def _oracle(path, ep, t0, horizon=16, n_obs=2):
    """Window of episode ``ep`` starting at relative step t0, read episode by episode."""
    from forcediff.data.replay_buffer import ReplayBuffer

    e = ReplayBuffer.open(path).get_episode(ep)
    L = len(e["action"])
    out = {}
    for k, v in e.items():
        T = horizon if k == "action" else n_obs
        out[k] = v[np.clip(np.arange(t0, t0 + T), 0, L - 1)]
    return out


def test_items_are_raw_schema_tensors_matching_the_episodes(buffer):
    ds = SequenceDataset(buffer)
    from forcediff.data.replay_buffer import ReplayBuffer

    lengths = ReplayBuffer.open(buffer).episode_lengths()
    assert len(ds) == int(np.sum(np.maximum(lengths - 7, 0)))
    item = ds[0]
    for k, f in ALL_FIELDS.items():
        T = 16 if k == "action" else 2
        assert item[k].shape == (T, *f.shape), k
        assert item[k].dtype == (torch.uint8 if k == "camera" else torch.float32)
    # window 0 = episode 0, t0 = -1 (one repeated frame); last window of episode 1
    ref = _oracle(buffer, 0, -1)
    for k in ALL_FIELDS:
        np.testing.assert_array_equal(item[k].numpy(), ref[k])
    i = lengths[0] - 7 + lengths[1] - 7 - 1
    ref = _oracle(buffer, 1, lengths[1] - 9)
    for k in ALL_FIELDS:
        np.testing.assert_array_equal(ds[int(i)][k].numpy(), ref[k])


def test_batched_in_memory_and_disk_paths_equal_per_item(buffer):
    mem = SequenceDataset(buffer)
    disk = SequenceDataset(buffer, in_memory=False)
    idx = np.random.default_rng(0).integers(0, len(mem), 24)
    bm, bd = mem.get_batch(idx), disk.get_batch(idx)
    for k in ALL_FIELDS:
        assert bm[k].shape[0] == 24
        torch.testing.assert_close(bm[k], bd[k], rtol=0, atol=0)
        for j in (0, 7, 23):
            torch.testing.assert_close(bm[k][j], disk[int(idx[j])][k], rtol=0, atol=0)
    with pytest.raises(IndexError):
        mem.get_batch([len(mem)])


def test_torch_dataloader_per_item_and_batched(buffer):
    ds = SequenceDataset(buffer, keys=["wrench", "action"])
    dl = torch.utils.data.DataLoader(ds, batch_size=5, shuffle=False)
    b = next(iter(dl))
    assert set(b) == {"wrench", "action"} and b["action"].shape == (5, 16, 8)
    torch.testing.assert_close(b["wrench"], ds.get_batch(np.arange(5))["wrench"])
    fast = torch.utils.data.DataLoader(ds, sampler=torch.utils.data.BatchSampler(
        torch.utils.data.SequentialSampler(ds), 5, False), batch_size=None)
    torch.testing.assert_close(next(iter(fast))["action"], b["action"])


def test_train_val_split_by_episode(buffer):
    tr = SequenceDataset(buffer, split="train", val_ratio=0.3, split_seed=1)
    va = tr.get_validation_dataset()
    assert not np.any(tr.episode_mask & va.episode_mask)
    assert va.episode_mask.sum() == 2 and len(tr) + len(va) == len(SequenceDataset(buffer))


def test_batch_loader_resume_is_exact(buffer):
    ds = SequenceDataset(buffer, keys=["action"])
    ref = [b["action"] for b in ds.batches(16, seed=4)] + [b["action"] for b in ds.batches(16, seed=4)]
    loader = ds.batches(16, seed=4)
    it = iter(loader)
    got = [next(it)["action"] for _ in range(3)]
    state = loader.state_dict()
    again = ds.batches(16, seed=4)
    again.load_state_dict(state)
    got += [b["action"] for b in again]
    assert len(got) == len(loader)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b)


def _window_set(batches):
    return sorted(w.numpy().tobytes() for b in batches for w in b["action"])


def test_streaming_epoch_yields_every_window_once_and_resumes(buffer):
    full = SequenceDataset(buffer, keys=["action", "camera"])
    all_windows = _window_set([full.get_batch(np.arange(len(full)))])
    sl = StreamingLoader(buffer, batch_size=10, episodes_per_block=3, keys=["action", "camera"], seed=2)
    n = len(sl)
    epoch0 = list(sl)
    assert len(epoch0) == n and sl.epoch == 1
    assert _window_set(epoch0) == all_windows
    no_prefetch = list(StreamingLoader(buffer, batch_size=10, episodes_per_block=3, keys=["action", "camera"],
                                       seed=2, prefetch=False))
    assert len(no_prefetch) == n
    for a, b in zip(no_prefetch, epoch0):
        torch.testing.assert_close(a["action"], b["action"])
    # camera frames travel with their actions
    b = epoch0[0]
    assert b["camera"].shape[1:] == (2, 128, 128, 3) and b["camera"].dtype == torch.uint8
    # resume mid-epoch 1
    ref = list(sl)
    sl2 = StreamingLoader(buffer, batch_size=10, episodes_per_block=3, keys=["action", "camera"], seed=2)
    sl2.set_epoch(1)
    it = iter(sl2)
    got = [next(it) for _ in range(4)]
    state = sl2.state_dict()
    sl3 = StreamingLoader(buffer, batch_size=10, episodes_per_block=3, keys=["action", "camera"], seed=2)
    sl3.load_state_dict(state)
    got += list(sl3)
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a["action"], b["action"])


def test_streaming_and_in_memory_windows_agree_with_pad_after(buffer):
    """pad_after = horizon - n_obs_steps: one window per step (its current frame), on both paths."""
    from forcediff.data.replay_buffer import ReplayBuffer

    full = SequenceDataset(buffer, keys=["action"], pad_after=14)
    assert len(full) == ReplayBuffer.open(buffer).n_steps
    sl = StreamingLoader(buffer, batch_size=7, episodes_per_block=2, keys=["action"], seed=1, pad_after=14)
    assert _window_set(list(sl)) == _window_set([full.get_batch(np.arange(len(full)))])
    val = SequenceDataset(buffer, keys=["action"], split="train", val_ratio=0.3, pad_after=14)
    assert val.get_validation_dataset().sampler.pad_after == 14


def test_streaming_ranks_get_disjoint_episodes_and_equal_batch_counts(buffer):
    loaders = [StreamingLoader(buffer, batch_size=4, episodes_per_block=2, keys=["action"], seed=0,
                               rank=r, world_size=2, drop_last=True) for r in range(2)]
    want = len(loaders[0])
    counts = [len(list(sl)) for sl in loaders]
    assert counts[0] == counts[1] == want > 0
    windows = [set(_window_set(list(sl))) for sl in loaders]
    assert not windows[0] & windows[1]


def test_normalizer_fits_from_a_replay_buffer_like_from_its_arrays(buffer):
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.replay_buffer import ReplayBuffer

    rb = ReplayBuffer.open(buffer)
    a = Normalizer().fit(rb)
    b = Normalizer().fit({k: rb[k] for k in ("tcp_pose", "wrench", "action")})
    for k, v in a.state_dict().items():
        torch.testing.assert_close(v, b.state_dict()[k])
    y = a.normalize("action", SequenceDataset(rb, keys=["action"]).get_batch(np.arange(50))["action"])
    assert y.shape == (50, 16, 8) and y.abs().max() <= 1.0 + 1e-5
