"""Windows over episodes (SequenceSampler), the episode-level train/val split, and a
resumable, shardable batch-index sampler (BatchSampler).

A window of ``horizon`` steps starts at episode-relative step t0 ∈ [−pad_before,
L − horizon + pad_after] with pad_before = n_obs_steps − 1 and, by default, pad_after =
n_action_steps − 1 (Diffusion Policy's padding); steps outside [0, L) repeat the episode's
first / last frame. With the default the last window's current frame is step L − 8, so an
episode's last seven steps are never a window's current step and its last action is only ever
the last executed action of one window. ``pad_after = horizon − n_obs_steps`` (the largest)
lets windows start up to the episode's last step (current frame L − 1, the actions after it
padded with the last one), so what the demonstrations do at their very end (the expert's
release) is learned from the states where it happens.

Observation keys read only the window's first ``n_obs_steps`` frames, ``action`` all
``horizon``: obs frame j and action j share time step t0 + j, so the actions executed after an
inference are ``action[:, n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps]``.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from forcediff.schema import ACTION_KEY, HORIZON, N_ACTION_STEPS, N_OBS_STEPS


def split_episodes(n_episodes: int, val_ratio: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Episode-level split: (train_mask, val_mask), boolean (n_episodes,), disjoint.

    ``round(val_ratio * n)`` episodes (at least 1 when val_ratio > 0 and n > 1, never all)
    go to validation, chosen by a permutation seeded with ``seed``.
    """
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    val = np.zeros(n_episodes, dtype=bool)
    n_val = int(round(val_ratio * n_episodes))
    if val_ratio > 0 and n_episodes > 1:
        n_val = min(max(n_val, 1), n_episodes - 1)
    val[np.random.default_rng(seed).permutation(n_episodes)[:n_val]] = True
    return ~val, val


def resolve_pad_after(pad_after: int | None, horizon: int = HORIZON, n_obs_steps: int = N_OBS_STEPS,
                      n_action_steps: int = N_ACTION_STEPS) -> int:
    """``pad_after`` (None = ``n_action_steps - 1``, Diffusion Policy's), checked against
    0 .. ``horizon - n_obs_steps`` (beyond it a window's current frame would lie past the end)."""
    if pad_after is None:
        return n_action_steps - 1
    if int(pad_after) != pad_after or not 0 <= pad_after <= horizon - n_obs_steps:
        raise ValueError(f"pad_after must be an integer in [0, {horizon - n_obs_steps}] "
                         f"(horizon - n_obs_steps), got {pad_after}")
    return int(pad_after)


def windows_per_episode(lengths, horizon: int = HORIZON, n_obs_steps: int = N_OBS_STEPS,
                        n_action_steps: int = N_ACTION_STEPS, pad_after: int | None = None) -> np.ndarray:
    """Number of windows of each episode of ``lengths`` (n_episodes,) steps."""
    pad = resolve_pad_after(pad_after, horizon, n_obs_steps, n_action_steps)
    return np.maximum(0, np.asarray(lengths, dtype=np.int64) - horizon + n_obs_steps + pad)


class SequenceSampler:
    """All padded windows of the selected episodes, with vectorised gathering.

    Args:
        episode_ends: (n_episodes,) exclusive end step of each episode (global step index).
        horizon, n_obs_steps, n_action_steps: window geometry (defaults: the paper's 16, 2, 8).
        episode_mask: optional boolean (n_episodes,) selecting the episodes to sample.
        key_horizons: steps read per key (default: ``action`` -> horizon, others -> n_obs_steps).
        pad_after: padded steps after each episode's end (default ``n_action_steps - 1``; at
            most ``horizon - n_obs_steps``, which makes the episode's last step a window's
            current step; see the module docstring).
    Attributes:
        indices: (n_windows, 3) int64 rows (episode start step, episode length, t0).
    """

    def __init__(self, episode_ends, horizon: int = HORIZON, n_obs_steps: int = N_OBS_STEPS,
                 n_action_steps: int = N_ACTION_STEPS, episode_mask=None,
                 key_horizons: Mapping[str, int] | None = None, pad_after: int | None = None):
        if not 1 <= n_obs_steps <= horizon or not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
            raise ValueError(f"impossible window: horizon={horizon}, n_obs_steps={n_obs_steps}, "
                             f"n_action_steps={n_action_steps} (need n_obs + n_act - 1 <= horizon)")
        ends = np.asarray(episode_ends, dtype=np.int64)
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        lengths = ends - starts
        if np.any(lengths <= 0):
            raise ValueError("episode_ends must be strictly increasing")
        if episode_mask is None:
            episode_mask = np.ones(len(ends), dtype=bool)
        episode_mask = np.asarray(episode_mask, dtype=bool)
        if episode_mask.shape != ends.shape:
            raise ValueError(f"episode_mask shape {episode_mask.shape} != ({len(ends)},)")
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.pad_before = n_obs_steps - 1
        self.pad_after = resolve_pad_after(pad_after, horizon, n_obs_steps, n_action_steps)
        self.key_horizons = dict(key_horizons or {})
        self.episode_mask = episode_mask
        rows = []
        for s, L in zip(starts[episode_mask], lengths[episode_mask]):
            t0 = np.arange(-self.pad_before, L - horizon + self.pad_after + 1, dtype=np.int64)
            rows.append(np.stack([np.full_like(t0, s), np.full_like(t0, L), t0], axis=1))
        self.indices = np.concatenate(rows) if rows else np.zeros((0, 3), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.indices)

    def steps_for(self, key: str) -> int:
        """Frames read for ``key``: horizon for the action, n_obs_steps for observations."""
        if key in self.key_horizons:
            return self.key_horizons[key]
        return self.horizon if key == ACTION_KEY else self.n_obs_steps

    def frame_indices(self, idx, n: int) -> np.ndarray:
        """Global step indices (B, n) of the first ``n`` frames of windows ``idx`` (B,),
        with edge repetition inside each episode."""
        rows = self.indices[np.asarray(idx, dtype=np.int64)]
        rel = rows[:, 2:3] + np.arange(n, dtype=np.int64)
        return rows[:, 0:1] + np.clip(rel, 0, rows[:, 1:2] - 1)

    def sample_batch(self, idx, data: Mapping[str, np.ndarray], keys=None) -> dict[str, np.ndarray]:
        """Gather windows ``idx`` (B,) from in-memory arrays: key -> (B, steps_for(key), ...)."""
        out = {}
        cache: dict[int, np.ndarray] = {}
        for k in (keys or data.keys()):
            n = self.steps_for(k)
            if n not in cache:
                cache[n] = self.frame_indices(idx, n)
            out[k] = data[k][cache[n]]
        return out

    def sample_sequence(self, i: int, data: Mapping[str, np.ndarray], keys=None) -> dict[str, np.ndarray]:
        """One window: key -> (steps_for(key), ...) numpy."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        return {k: v[0] for k, v in self.sample_batch([i % len(self)], data, keys).items()}


class BatchSampler:
    """Seeded, resumable, rank-sharded batches of indices into ``n`` samples.

    Each epoch draws a permutation from ``seed + epoch`` (or keeps order without shuffle),
    pads it by wrapping (or truncates it with ``drop_last``) to a multiple of ``world_size``,
    keeps this rank's share ``perm[rank::world_size]`` and cuts it into batches; every rank
    yields the same number of batches (DDP-safe). Iterating resumes at :attr:`position`
    within :attr:`epoch` and advances to the next epoch at the end, so saving
    :meth:`state_dict` after any batch and loading it into a fresh sampler continues with
    exactly the next batch.

    Args:
        n: number of samples (windows).
        batch_size: samples per batch.
        shuffle, seed: permutation per epoch.
        drop_last: drop this rank's last incomplete batch (and the world-size remainder).
        rank, world_size: distributed shard.
    """

    def __init__(self, n: int, batch_size: int, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False, rank: int = 0, world_size: int = 1):
        if batch_size < 1 or n < 0:
            raise ValueError(f"need batch_size >= 1 and n >= 0, got {batch_size}, {n}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        self.n, self.batch_size, self.shuffle, self.seed = int(n), int(batch_size), bool(shuffle), int(seed)
        self.drop_last, self.rank, self.world_size = bool(drop_last), int(rank), int(world_size)
        self.epoch, self.position = 0, 0

    def epoch_indices(self, epoch: int | None = None) -> np.ndarray:
        """This rank's sample order for ``epoch`` (default: the current one)."""
        epoch = self.epoch if epoch is None else epoch
        if self.shuffle:
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        else:
            perm = np.arange(self.n)
        w = self.world_size
        if self.drop_last:
            perm = perm[: (self.n // w) * w]
        elif self.n % w and self.n:
            perm = np.concatenate([perm, np.resize(perm, w - self.n % w)])
        return perm[self.rank::w]

    def batches(self, epoch: int | None = None) -> list[np.ndarray]:
        mine = self.epoch_indices(epoch)
        n_full = len(mine) // self.batch_size
        cut = n_full * self.batch_size if self.drop_last else len(mine)
        return [mine[i:i + self.batch_size] for i in range(0, cut, self.batch_size)]

    def __len__(self) -> int:
        """Batches per epoch on this rank."""
        per_rank = (self.n // self.world_size if self.drop_last
                    else -(-self.n // self.world_size))
        return per_rank // self.batch_size if self.drop_last else -(-per_rank // self.batch_size)

    def __iter__(self):
        batches = self.batches()
        while self.position < len(batches):
            b = batches[self.position]
            self.position += 1
            yield b
        self.epoch += 1
        self.position = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.position = int(epoch), 0

    def state_dict(self) -> dict:
        """Plain ints: enough to resume exactly (with the same n, batch_size, ranks)."""
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed, "n": self.n,
                "batch_size": self.batch_size, "world_size": self.world_size}

    def load_state_dict(self, state: Mapping) -> None:
        for k in ("n", "batch_size", "world_size", "seed"):
            if k in state and int(state[k]) != getattr(self, k):
                raise ValueError(f"BatchSampler state has {k}={state[k]}, this sampler {getattr(self, k)}")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])
