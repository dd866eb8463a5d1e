"""The data of a training job: the task's dataset (the simulator's collected with the expert on
first use), the episodes used and their train/validation split, the datasets and the
normaliser's source, and the per-step extras (auxiliary target labels, frozen-encoder
features)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from forcediff.task import DEFAULT_ENV
from forcediff.workspace.config import ConfigError, MissingPathError, TaskConfig, TrainConfig
from forcediff.workspace.distributed import Dist
from forcediff.workspace.run_context import log, resolve_path


# ----------------------------------------------------------------------------- dataset
def collect_task_dataset(path: Path, task: TaskConfig) -> None:
    """Collect the simulator dataset with the expert (lazy import of forcediff.collect, which
    holds a file lock so concurrent callers collect only once)."""
    from forcediff.collect import ensure_dataset

    check_sim_demo_count(task, path)

    ensure_dataset(path, demos_wanted(task), env=dict(task.env) if task.env else None,
                   agent=dict(task.agent) if task.agent else None, workers=task.collect_workers,
                   max_attempts=task.collect_max_attempts, progress=True,
                   perturbation=dict(task.collect_perturbation) if task.collect_perturbation else None)


def demos_wanted(task: TaskConfig) -> int:
    """Demonstrations the task's buffer must hold: ``n_demos`` for training plus
    ``n_val_demos`` validation episodes (the next seeds of the same collection)."""
    return int(task.n_demos) + int(task.n_val_demos)


def check_sim_demo_count(task: TaskConfig, path: Path) -> None:
    """``task.n_demos = 0`` means every episode of an existing buffer: on a sim task whose
    buffer at ``path`` is missing or empty there is nothing to use and nothing to collect, so
    it is refused at once (on a real task 0 stays valid; its buffer must exist anyway)."""
    if task.source == "sim" and task.n_demos < 1 and not dataset_ready(path, 1):
        raise ConfigError(f"config key `task.n_demos`: 0 means every episode of task.dataset_path, "
                          f"but {path} holds none; on a sim task set task.n_demos to the number of "
                          "demonstrations to collect")


def dataset_ready(path: Path, n_demos: int) -> bool:
    """True when ``path`` is a replay buffer with at least ``n_demos`` episodes."""
    if not path.exists():
        return False
    from forcediff.data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.open(path, mode="r")
    try:
        return buf.n_episodes >= n_demos
    finally:
        buf.close()


def ensure_task_dataset(c: TrainConfig, dist: Dist) -> Path:
    """The task's dataset path, collecting it first for the simulator (rank 0, once)."""
    path = resolve_path(c.task.dataset_path)
    if c.task.source == "real":
        if not path.exists():
            raise MissingPathError(
                f"task {c.task.name}: recorded dataset {path} does not exist (task.dataset_path). "
                "Record demonstrations on the robot first (experiments/teleop.py robot=flexiv "
                f"out={path}) or point task.dataset_path at an existing buffer.")
        return path
    if dist.is_main and not dataset_ready(path, demos_wanted(c.task)):
        log(f"dataset {path} is missing or has fewer than {demos_wanted(c.task)} demonstrations: "
            f"collecting them with the expert first ({c.task.collect_workers} workers)")
        collect_task_dataset(path, c.task)
    dist.barrier()  # other ranks wait here while rank 0 collects
    return path


def select_episodes(buffer, c: TrainConfig) -> list[int]:
    """Episodes to use: successful ones only (``task.only_successful``), at most ``n_demos``
    (plus ``n_val_demos`` when set; :func:`split_train_val` puts those last in validation)."""
    outcomes = buffer.meta_values("outcome")
    eps = [i for i in range(buffer.n_episodes)
           if not c.task.only_successful or outcomes[i] in (None, "success")]
    if c.task.n_demos > 0:
        eps = eps[: c.task.n_demos + c.task.n_val_demos]
    if not eps:
        raise ValueError(f"dataset {buffer.path}: no usable episodes (only_successful="
                         f"{c.task.only_successful}, outcomes {sorted(set(map(str, outcomes)))})")
    if c.task.n_val_demos > 0 and len(eps) < c.task.n_demos + c.task.n_val_demos:
        raise ValueError(f"dataset {buffer.path}: {len(eps)} usable episodes, task.n_demos + "
                         f"task.n_val_demos = {c.task.n_demos} + {c.task.n_val_demos} wanted")
    return eps


def episodes_note(buffer, episodes: list[int], c: TrainConfig) -> str:
    """Why :func:`select_episodes` used fewer than all of ``buffer``'s episodes (``""`` when it
    used them all): the scale's ``task.n_demos`` cap and/or ``task.only_successful``."""
    n = buffer.n_episodes
    if len(episodes) == n:
        return ""
    reasons = []
    if c.task.only_successful:
        outcomes = buffer.meta_values("outcome")
        failed = sum(o not in (None, "success") for o in outcomes)
        if failed:
            reasons.append(f"{failed} unsuccessful skipped (task.only_successful=true)")
    if c.task.n_demos > 0:
        val = f" + task.n_val_demos={c.task.n_val_demos}" if c.task.n_val_demos else ""
        reasons.append(f"at most task.n_demos={c.task.n_demos}{val} (scale={c.scale_name}); "
                       "task.n_demos=0 uses every episode")
    return ": " + "; ".join(reasons)


def split_train_val(episodes: list[int], c: TrainConfig) -> tuple[list[int], list[int]]:
    """Training and validation episodes. With ``task.n_val_demos`` > 0 the first ``n_demos``
    train and the next ``n_val_demos`` validate (``data.val_fraction`` is not used); otherwise
    a seeded ``data.val_fraction`` of the episodes is held out."""
    if c.task.n_val_demos > 0:
        return episodes[: c.task.n_demos], episodes[c.task.n_demos: c.task.n_demos + c.task.n_val_demos]
    from forcediff.data.sampler import split_episodes

    train_mask, val_mask = split_episodes(len(episodes), c.data.val_fraction, c.data.split_seed)
    return ([e for e, m in zip(episodes, train_mask) if m], [e for e, m in zip(episodes, val_mask) if m])


def check_zero_filled(buffer, episodes: list[int], modalities: dict[str, bool]) -> None:
    """Refuse to train a policy that sees a modality some episode only has as zeros (an
    import's ``zero_filled`` keys, :mod:`forcediff.data.diffusion_policy`), naming it."""
    from forcediff.data.diffusion_policy import ZERO_FILLED

    for i in episodes:
        seen = [k for k in buffer.episode_meta(i).get(ZERO_FILLED) or [] if modalities.get(k)]
        if seen:
            raise ValueError(
                f"dataset {buffer.path}: episode {i} has no real {seen[0]} data (zero-filled on import), "
                f"so only a policy that masks {seen[0]} can train on it; this run's modalities are "
                f"{modalities} (pick an ablation with {seen[0]}: false)")


# ----------------------------------------------------------------------------- datasets
def aux_target_labels(buffer, c: TrainConfig, dist: Dist) -> dict[str, np.ndarray]:
    """The privileged per-step target labels of ``policy.aux_target``
    (:func:`forcediff.data.aux_target.load_or_compute_labels`, from the task's environment):
    rank 0 computes them (resetting one environment per uncached episode) and writes the
    sidecar cache; the other ranks then read it. A real-robot task is refused."""
    from forcediff.data.aux_target import load_or_compute_labels

    if c.task.source != "sim":
        raise ConfigError(f"config key `policy.aux_target.enabled`: the auxiliary target loss needs the "
                          f"simulator's privileged target pose, but task {c.task.name} is recorded on the "
                          f"robot (task.source={c.task.source}); set policy.aux_target.enabled=false")
    env = dict(c.task.env) if c.task.env else dict(DEFAULT_ENV)
    labels = load_or_compute_labels(buffer, env) if dist.is_main else None
    dist.barrier()
    if labels is None:
        labels = load_or_compute_labels(buffer, env)
    return labels


def training_steps(buffer, episodes: list[int], *per_step: np.ndarray) -> list[np.ndarray]:
    """The rows of each buffer-aligned per-step array (n_steps, ...) that belong to ``episodes``."""
    starts, ends = buffer.episode_starts[episodes], buffer.episode_ends[episodes]
    rows = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)] or [np.zeros(0, int)])
    return [a[rows] for a in per_step]


def frozen_features(policy, buffer, data_path: Path, dist: Dist, progress: bool):
    """The frozen encoders' cached features (:func:`forcediff.model.feature_cache.cached_inputs`:
    rank 0 computes or reads the cache beside the buffer, the other ranks then read it) and
    the raw keys they replace."""
    from forcediff.model.feature_cache import cached_inputs

    out = cached_inputs(policy, buffer, data_path, progress) if dist.is_main else None
    dist.barrier()
    return out if out is not None else cached_inputs(policy, buffer, data_path, False)


def make_datasets(buffer, train_eps: list[int], val_eps: list[int], policy, in_memory: bool,
                  extra: dict[str, np.ndarray] | None = None, pad_after: int | None = None,
                  skip_keys=()):
    """:class:`forcediff.data.dataset.SequenceDataset` over the training and validation
    episodes, with the policy's window geometry (and ``data.pad_after``). The training windows
    live in RAM when ``in_memory``; validation (a few episodes) reads from the zarr store, so the
    buffer is not copied twice. ``extra``: per-step arrays beside the buffer's keys (the auxiliary
    target labels, the frozen encoders' features), in both datasets; ``skip_keys``: buffer keys
    not loaded (the images whose features ``extra`` holds)."""
    from forcediff.data.dataset import SequenceDataset
    from forcediff.schema import ALL_FIELDS, HORIZON, N_ACTION_STEPS, N_OBS_STEPS

    keys = [k for k in ALL_FIELDS if k in buffer.keys and k not in skip_keys]
    geo = dict(horizon=int(getattr(policy, "horizon", HORIZON)),
               n_obs_steps=int(getattr(policy, "n_obs_steps", N_OBS_STEPS)),
               n_action_steps=int(getattr(policy, "n_action_steps", N_ACTION_STEPS)), pad_after=pad_after)

    def mask(eps):
        m = np.zeros(buffer.n_episodes, dtype=bool)
        m[list(eps)] = True
        return m

    train = SequenceDataset(buffer, keys=keys, episode_mask=mask(train_eps), in_memory=in_memory,
                            extra=extra, **geo)
    val = SequenceDataset(buffer, keys=keys, episode_mask=mask(val_eps), in_memory=False, extra=extra,
                          **geo) if val_eps else None
    return train, val


def normalizer_source(buffer, episodes: list[int], policy=None, pad_after: int | None = None
                      ) -> dict[str, np.ndarray]:
    """Every step of ``episodes`` for the fitted (low-dim) keys, key -> (N, ...), for
    ``Normalizer.fit``: the normaliser sees the training episodes only.

    When ``policy`` predicts positions relative to the current TCP
    (``action_position="relative"``), ``action`` holds instead the targets of every training
    window, (n_windows * horizon, 8), made by ``policy.action_target`` from the same padded
    windows the sampler yields, so the fitted range is the range the network is trained on.
    """
    from forcediff.data.normalizer import FITTED_KEYS
    from forcediff.data.sampler import SequenceSampler
    from forcediff.schema import ACTION_KEY

    parts = [buffer.get_episode(i, keys=FITTED_KEYS) for i in episodes]
    src = {k: np.concatenate([p[k] for p in parts]) for k in FITTED_KEYS}
    if policy is None or getattr(policy, "action_position", "absolute") == "absolute":
        return src
    ends = np.cumsum([len(p[ACTION_KEY]) for p in parts])
    sampler = SequenceSampler(ends, horizon=policy.horizon, n_obs_steps=policy.n_obs_steps,
                              n_action_steps=policy.n_action_steps, pad_after=pad_after)
    windows = sampler.sample_batch(np.arange(len(sampler)), src, keys=(ACTION_KEY, "tcp_pose"))
    target = policy.action_target(torch.from_numpy(windows[ACTION_KEY]).double(),
                                  torch.from_numpy(windows["tcp_pose"]).double())
    src[ACTION_KEY] = target.reshape(-1, target.shape[-1]).numpy()
    return src


def iter_limited(loader, max_batches: int | None):
    """At most ``max_batches`` batches of ``loader``'s current epoch."""
    for j, batch in enumerate(loader):
        if max_batches is not None and j >= max_batches:
            break
        yield batch
