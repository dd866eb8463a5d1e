"""Datasets yielding raw schema tensors, in RAM or streamed from a zarr replay buffer.

Every path yields the format ``DiffusionPolicy.predict_action`` receives at run time:
``camera`` (B, n_obs_steps, 128, 128, 3) uint8, ``tactile`` (B, n_obs_steps, 2, 49, 3) N,
``wrench`` (B, n_obs_steps, 6), ``tcp_pose`` (B, n_obs_steps, 7), ``pressure``
(B, n_obs_steps, 1) kPa, ``action`` (B, horizon, 8); float32 except the camera. No tactile
image, binary pressure, normalisation or ablation mask is applied here (the policy does it).

Three ways to read:

* :class:`SequenceDataset` ``__getitem__`` — one window (T, ...), for a torch ``DataLoader``.
* :meth:`SequenceDataset.get_batch` / :class:`BatchLoader` — whole batches gathered with one
  vectorised fancy-index per key from an in-memory copy (``in_memory=True``) or, with
  ``in_memory=False``, one chunk-deduplicated orthogonal read per key from zarr.
* :class:`StreamingLoader` — for buffers larger than RAM: episodes are visited in a seeded
  random order, ``episodes_per_block`` at a time read contiguously from disk, and batches are
  drawn (shuffled) from the windows of the block in RAM (a block shuffle).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import torch

from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.data.sampler import BatchSampler, SequenceSampler, split_episodes, windows_per_episode
from forcediff.schema import HORIZON, N_ACTION_STEPS, N_OBS_STEPS


def _open(source) -> ReplayBuffer:
    if isinstance(source, ReplayBuffer):
        return source
    return ReplayBuffer.open(Path(source), mode="r")


def _episode_mask(buffer: ReplayBuffer, split: str, val_ratio: float, seed: int, episode_mask):
    if episode_mask is not None:
        return np.asarray(episode_mask, dtype=bool)
    train, val = split_episodes(buffer.n_episodes, val_ratio, seed)
    return {"train": train, "val": val, "all": np.ones_like(train)}[split]


def to_torch(batch: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """numpy batch -> torch tensors (zero-copy where the array is contiguous)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


class SequenceDataset(torch.utils.data.Dataset):
    """Padded windows of a replay buffer as raw schema tensors.

    Args:
        source: a :class:`ReplayBuffer` or its path.
        horizon, n_obs_steps, n_action_steps: window geometry (paper: 16, 2, 8).
        keys: data keys to yield (default: all keys of the buffer).
        pad_after: padded steps after each episode (:class:`~forcediff.data.sampler.SequenceSampler`).
        split: 'train', 'val' or 'all' episodes, from :func:`split_episodes`
            (``val_ratio``, ``split_seed``); or pass ``episode_mask`` directly.
        in_memory: copy the selected keys into RAM once (fast) or read from zarr per request.
        extra: optional per-step arrays that are not in the buffer, key -> (buffer.n_steps, ...)
            aligned with the buffer's steps (e.g. the privileged labels of
            :mod:`forcediff.data.aux_target`); held in RAM whatever ``in_memory`` and gathered
            like an observation key (the window's first ``n_obs_steps`` frames).
    """

    def __init__(self, source, horizon: int = HORIZON, n_obs_steps: int = N_OBS_STEPS,
                 n_action_steps: int = N_ACTION_STEPS, keys: Iterable[str] | None = None,
                 split: str = "all", val_ratio: float = 0.0, split_seed: int = 0,
                 episode_mask=None, in_memory: bool = True, extra: Mapping[str, np.ndarray] | None = None,
                 pad_after: int | None = None):
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        self.buffer = _open(source)
        self.keys = tuple(keys or self.buffer.keys)
        missing = [k for k in self.keys if k not in self.buffer]
        if missing:
            raise KeyError(f"replay buffer {self.buffer.path} has no key(s) {missing}")
        self._geometry = dict(horizon=horizon, n_obs_steps=n_obs_steps, n_action_steps=n_action_steps,
                              pad_after=pad_after)
        self._split = dict(val_ratio=val_ratio, split_seed=split_seed)
        self.episode_mask = _episode_mask(self.buffer, split, val_ratio, split_seed, episode_mask)
        self.sampler = SequenceSampler(self.buffer.episode_ends, episode_mask=self.episode_mask,
                                       **self._geometry)
        self.in_memory = bool(in_memory)
        self._n_steps = self.buffer.n_steps
        if self.in_memory:
            self._data = self.buffer.load(self.keys)
        else:
            self._data = {k: self.buffer.zarr_array(k) for k in self.keys}
        self.extra = {k: np.asarray(v) for k, v in (extra or {}).items()}
        for k, v in self.extra.items():
            if k in self.keys or len(v) != self._n_steps:
                raise ValueError(f"extra array {k!r}: needs a new key and {self._n_steps} steps "
                                 f"(one per buffer step), got {len(v)}")

    def get_validation_dataset(self) -> "SequenceDataset":
        """The complementary 'val' split (same geometry, keys and storage mode)."""
        return SequenceDataset(self.buffer, keys=self.keys, split="val", in_memory=self.in_memory,
                               extra=self.extra, **self._geometry, **self._split)

    def __len__(self) -> int:
        return len(self.sampler)

    def _gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        out = self._gather_data(idx)
        if self.extra:
            out.update(self.sampler.sample_batch(idx, self.extra))
        return out

    def _gather_data(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        if self.in_memory:
            return self.sampler.sample_batch(idx, self._data, self.keys)
        out = {}
        for k in self.keys:
            frames = self.sampler.frame_indices(idx, self.sampler.steps_for(k))
            uniq, inv = np.unique(frames, return_inverse=True)
            block = self._data[k].get_orthogonal_selection((uniq,))  # each chunk decoded once
            out[k] = block[inv.reshape(frames.shape)]
        return out

    def get_batch(self, indices) -> dict[str, torch.Tensor]:
        """Windows ``indices`` (B,) -> key -> (B, T_key, ...) torch tensors."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"window index out of range ({len(self)} windows)")
        return to_torch(self._gather(idx % max(len(self), 1)))

    def __getitem__(self, i) -> dict[str, torch.Tensor]:
        """One window ``i`` (int): key -> (T_key, ...); a sequence/array of indices gives the
        batch (B, T_key, ...), so ``DataLoader(ds, sampler=<batches of indices>,
        batch_size=None)`` fetches whole batches vectorised."""
        if np.ndim(i) == 0:
            return {k: v[0] for k, v in self.get_batch([int(i)]).items()}
        return self.get_batch(i)

    def batches(self, batch_size: int, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                rank: int = 0, world_size: int = 1) -> "BatchLoader":
        """A resumable, rank-sharded batch iterator over this dataset."""
        return BatchLoader(self, BatchSampler(len(self), batch_size, shuffle=shuffle, seed=seed,
                                              drop_last=drop_last, rank=rank, world_size=world_size))


class BatchLoader:
    """Iterate whole batches of a :class:`SequenceDataset` (one epoch per ``iter``).

    ``state_dict``/``load_state_dict`` (plain ints) resume exactly at the next batch.
    """

    def __init__(self, dataset: SequenceDataset, sampler: BatchSampler):
        self.dataset, self.sampler = dataset, sampler

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self):
        for idx in self.sampler:
            yield self.dataset.get_batch(idx)

    @property
    def epoch(self) -> int:
        return self.sampler.epoch

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def state_dict(self) -> dict:
        return self.sampler.state_dict()

    def load_state_dict(self, state: Mapping) -> None:
        self.sampler.load_state_dict(state)


class StreamingLoader:
    """Block-shuffled batches streamed from disk, for buffers larger than RAM.

    Each epoch permutes the selected episodes with ``seed + epoch``, gives rank r the episodes
    ``perm[r::world_size]``, and walks them ``episodes_per_block`` at a time: the block's
    episodes are read contiguously from zarr (the only disk reads), their windows are shuffled
    and cut into batches (a batch never spans two blocks; ``drop_last`` drops each block's
    incomplete batch). Every rank yields the same number of batches per epoch (the smallest
    rank's count), so DDP never waits on a missing batch. RAM use ≈ ``episodes_per_block``
    episodes (twice that with ``prefetch``, which decodes the next block in a background
    thread while this one is consumed). ``state_dict`` (epoch, position in batches) resumes
    exactly.
    """

    def __init__(self, source, batch_size: int, episodes_per_block: int = 8, horizon: int = HORIZON,
                 n_obs_steps: int = N_OBS_STEPS, n_action_steps: int = N_ACTION_STEPS,
                 keys: Iterable[str] | None = None, split: str = "all", val_ratio: float = 0.0,
                 split_seed: int = 0, episode_mask=None, seed: int = 0, drop_last: bool = False,
                 rank: int = 0, world_size: int = 1, prefetch: bool = True, pad_after: int | None = None):
        self.buffer = _open(source)
        self.prefetch = bool(prefetch)
        self.keys = tuple(keys or self.buffer.keys)
        self.batch_size, self.episodes_per_block = int(batch_size), int(episodes_per_block)
        self.geometry = dict(horizon=horizon, n_obs_steps=n_obs_steps, n_action_steps=n_action_steps,
                             pad_after=pad_after)
        mask = _episode_mask(self.buffer, split, val_ratio, split_seed, episode_mask)
        self.episodes = np.flatnonzero(mask)
        self.seed, self.drop_last, self.rank, self.world_size = int(seed), bool(drop_last), rank, world_size
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        lengths = self.buffer.episode_lengths()
        self._windows = windows_per_episode(lengths, **self.geometry)
        self.epoch, self.position = 0, 0

    def _plan(self, epoch: int, rank: int) -> list[tuple[np.ndarray, int]]:
        """[(episode ids of block, batches in block)] for ``rank`` in ``epoch``."""
        perm = self.episodes[np.random.default_rng([self.seed, epoch]).permutation(len(self.episodes))]
        mine = perm[rank::self.world_size]
        plan = []
        for b in range(0, len(mine), self.episodes_per_block):
            eps = np.sort(mine[b:b + self.episodes_per_block])
            n = int(self._windows[eps].sum())
            plan.append((eps, n // self.batch_size if self.drop_last else -(-n // self.batch_size)))
        return plan

    def __len__(self) -> int:
        """Batches per epoch (equal on every rank)."""
        return min(sum(n for _, n in self._plan(self.epoch, r)) for r in range(self.world_size))

    def _load_block(self, eps: np.ndarray):
        starts, ends = self.buffer.episode_starts[eps], self.buffer.episode_ends[eps]
        data = {k: np.concatenate([self.buffer.zarr_array(k)[s:e] for s, e in zip(starts, ends)])
                for k in self.keys}
        sampler = SequenceSampler(np.cumsum(ends - starts), **self.geometry)
        return data, sampler

    def __iter__(self):
        total = len(self)
        plan = self._plan(self.epoch, self.rank)
        # blocks still (partly) to yield: skip those consumed before a resume
        todo, done = [], 0
        for bi, (eps, n_batches) in enumerate(plan):
            n_batches = max(0, min(n_batches, total - done))
            if n_batches and done + n_batches > self.position:
                todo.append((bi, eps, n_batches, done))
            done += n_batches
        pool = ThreadPoolExecutor(1) if self.prefetch else None
        try:
            nxt = None
            for t, (bi, eps, n_batches, first) in enumerate(todo):
                data, sampler = nxt.result() if nxt is not None else self._load_block(eps)
                nxt = None
                if pool is not None and t + 1 < len(todo):  # decode the next block meanwhile
                    nxt = pool.submit(self._load_block, todo[t + 1][1])
                order = np.random.default_rng([self.seed, self.epoch, bi]).permutation(len(sampler))
                for j in range(max(0, self.position - first), n_batches):
                    idx = order[j * self.batch_size:(j + 1) * self.batch_size]
                    self.position = first + j + 1
                    yield to_torch(sampler.sample_batch(idx, data, self.keys))
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        self.epoch += 1
        self.position = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.position = int(epoch), 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed}

    def load_state_dict(self, state: Mapping) -> None:
        if int(state.get("seed", self.seed)) != self.seed:
            raise ValueError(f"StreamingLoader state seed {state['seed']} != {self.seed}")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])
