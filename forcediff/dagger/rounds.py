"""DAgger's rounds, each stage resumable: ``prepare`` (the demonstrations copied into the
run's own buffer), then per round ``rollout`` → ``train`` → ``evaluate``, then ``final``.

Layout of the working folder ``OUT``::

    OUT/buffer.zarr               demonstrations + every round's labelled episodes
    OUT/round_0/                  the base policy's evaluation on eval_seed(eval_first_scene ..)
    OUT/round_<k>/state.json      the stages of round k that are done, with their summaries
    OUT/round_<k>/train/          the round's training run (checkpoints/latest.pt)
    OUT/round_<k>/eval/           evaluation on eval_seed(eval_first_scene ..)
    OUT/round_<k>/summary.json    the round's summary (also printed as one line)
    OUT/final_eval/               the last round's policy on eval_seed(final_first_scene ..)
    RESULTS/dagger.json, dagger.md, figures/dagger_rounds.png    the final row, the rounds, the report

A kill at any point loses at most the episode or training epoch in flight: rollout episodes are
appended atomically and found again by their meta (``collection: dagger``, ``round``); a round's
training resumes its own ``latest.pt`` (same buffer, same config); evaluation keeps the
episodes already recorded (``resume=True``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

from forcediff.atomic import write_json_atomic
from forcediff.task import train_seed
from forcediff.workspace.config import ConfigError

COLLECTION = "dagger"
"""``collection`` of every episode DAgger appends (per-episode meta of the buffer). Its
``source`` stays where the data came from (``sim``): the buffer's convention, which the
auxiliary target loss and conversions read."""
STAGES = ("rollout", "train", "evaluate")
OPERATOR_TARGET = "forcediff.operator.agent.OperatorAgent"
EPOCH_STEPS = 50
"""A round's training checkpoints every this many optimiser steps (its resume granularity)."""


class DaggerError(ConfigError):
    """Bad DAgger settings or a working folder that does not fit them (one line, naming the key)."""


@dataclass
class Settings:
    """The keys of ``conf/dagger.yaml`` (see there), checked."""

    out: Path
    base_checkpoint: Path
    base_buffer: Path
    rounds: int
    episodes_per_round: int
    betas: list[float]
    first_scene: int
    max_steps: int | None
    seed: int
    device: str
    steps_per_round: int
    lr_warmup_steps: int
    val_fraction: float
    evaluate_every_round: bool
    eval_first_scene: int
    eval_n_scenes: int
    final_evaluation: bool
    final_first_scene: int
    final_n_scenes: int
    eval_max_steps: int | None
    workers: Any
    rollout_workers: Any
    envs_per_worker: int
    results: Path
    study_results: Path
    progress: bool


def settings(d: DictConfig, train_cfg: DictConfig, ablation: str) -> Settings:
    """:class:`Settings` from the composed ``conf/dagger.yaml`` and training config; defaults
    that depend on the scale and the ablation filled in."""
    scale = str(train_cfg.scale_name)
    rounds = _int(d, "rounds", 1)
    beta = list(d.beta) if OmegaConf.is_list(d.beta) else [d.beta]
    if len(beta) != 1 and len(beta) < rounds:
        raise DaggerError(f"config key `beta`: {len(beta)} values for rounds={rounds} (give 1, or at "
                          f"least {rounds}: the first {rounds} are used)")
    betas = [float(b) for b in beta] * rounds if len(beta) == 1 else [float(b) for b in beta[:rounds]]
    if not all(0.0 <= b <= 1.0 for b in betas):
        raise DaggerError(f"config key `beta`: values must lie in [0, 1], got {betas}")
    out = Path(d.out or f"outputs/dagger_{scale}_{ablation}")
    base = d.base_checkpoint or f"outputs/ablation_{scale}/train/{ablation}/checkpoints/best"
    results = d.results or ("results/desk_beyond" if scale == "desk" else str(out / "results"))
    val = float(d.val_fraction)
    if not 0.0 <= val < 1.0:
        raise DaggerError(f"config key `val_fraction`: must lie in [0, 1), got {val}")
    return Settings(
        out=out, base_checkpoint=Path(base), base_buffer=Path(d.base_buffer or train_cfg.task.dataset_path),
        rounds=rounds, episodes_per_round=_int(d, "episodes_per_round", 1), betas=betas,
        first_scene=_int(d, "first_scene", 0), max_steps=_int(d, "max_steps", 1, optional=True),
        seed=int(d.rollout_seed), device=str(d.device), steps_per_round=_int(d, "steps_per_round", 1),
        lr_warmup_steps=_int(d, "lr_warmup_steps", 0), val_fraction=val,
        evaluate_every_round=bool(d.evaluate_every_round), eval_first_scene=_int(d, "eval_first_scene", 0),
        eval_n_scenes=_int(d, "eval_n_scenes", 1), final_evaluation=bool(d.final_evaluation),
        final_first_scene=_int(d, "final_first_scene", 0), final_n_scenes=_int(d, "final_n_scenes", 1),
        eval_max_steps=_int(d, "eval_max_steps", 1, optional=True), workers=d.workers,
        rollout_workers=d.rollout_workers,
        envs_per_worker=_int(d, "envs_per_worker", 1), results=Path(results),
        study_results=Path(d.study_results), progress=bool(d.progress))


def _int(d: DictConfig, key: str, low: int, optional: bool = False) -> int | None:
    from forcediff.arguments import checked_int

    return checked_int(key, d.get(key), low, optional=optional, error=DaggerError)


# ----------------------------------------------------------------------------- state
def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` atomically (a kill leaves the old file or the new one)."""
    write_json_atomic(path, data, default=float)


class RoundState:
    """``OUT/round_<k>/state.json``: which stages of round ``k`` are done, and their results."""

    def __init__(self, out: Path, k: int):
        self.dir = out / f"round_{k}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "state.json"
        self.data: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, stage: str) -> bool:
        return stage in self.data

    def mark(self, stage: str, result: Mapping[str, Any]) -> None:
        self.data[stage] = dict(result)
        _write_json(self.path, self.data)


# ----------------------------------------------------------------------------- prepare
def prepare_buffer(s: Settings) -> Path:
    """``OUT/buffer.zarr``: the base buffer's episodes (with their meta) copied once, through
    the buffer's own append (its integrity checks apply); built beside and renamed, so a kill
    leaves no half copy. The base buffer's sidecar caches (frozen encoders' features, the
    auxiliary loss's target poses) are copied with it: they hold for the same episodes, and a
    round's training then encodes only the episodes it appended."""
    from forcediff.data.aux_target import cache_path as aux_cache_path
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.model.feature_cache import cache_dir

    path = s.out / "buffer.zarr"
    if path.exists():
        return path
    if not s.base_buffer.exists():
        raise DaggerError(f"config key `base_buffer`: {s.base_buffer} does not exist (the demonstrations "
                          "the base policy was trained on; collect them with the study first)")
    s.out.mkdir(parents=True, exist_ok=True)
    tmp = s.out / "buffer.zarr.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    with ReplayBuffer.open(s.base_buffer, mode="r") as src, ReplayBuffer.create(tmp, keys=src.keys) as dst:
        for i in _bar(range(src.n_episodes), "copying demonstrations", s.progress):
            meta = {k: v for k, v in src.episode_meta(i).items() if k != "length"}
            dst.add_episode(src.get_episode(i), meta=meta)
    if cache_dir(s.base_buffer).is_dir():
        shutil.rmtree(cache_dir(path), ignore_errors=True)
        shutil.copytree(cache_dir(s.base_buffer), cache_dir(path))
    if aux_cache_path(s.base_buffer).is_file():
        shutil.copyfile(aux_cache_path(s.base_buffer), aux_cache_path(path))
    os.replace(tmp, path)
    return path


def _bar(it, desc: str, enabled: bool, total: int | None = None):
    from tqdm.auto import tqdm

    return tqdm(it, desc=desc, total=total, disable=not enabled, dynamic_ncols=True)


# ----------------------------------------------------------------------------- rollout
def round_seeds(s: Settings, k: int) -> list[int]:
    """Training-scene seeds of round ``k`` (1-based); never an evaluation seed."""
    first = s.first_scene + (k - 1) * s.episodes_per_round
    return [train_seed(first + j) for j in range(s.episodes_per_round)]


def labeller_spec(train_cfg: DictConfig) -> dict:
    """The operator's spec: the training task's demonstrator when that is the operator (the
    desk and paper scales' settings), else the operator with its defaults."""
    agent = OmegaConf.to_container(train_cfg.task.agent, resolve=True) if train_cfg.task.get("agent") else {}
    return dict(agent) if agent.get("_target_") == OPERATOR_TARGET else {"_target_": OPERATOR_TARGET}


def rollout(s: Settings, k: int, checkpoint: Path, env_spec: Mapping[str, Any], labeller: Mapping[str, Any],
            buffer_path: Path) -> dict:
    """Round ``k``'s episodes: the policy of ``checkpoint`` mixed with the operator (β of the
    round), labelled by the operator, appended to the buffer in seed order; seeds already there
    are skipped. With ``rollout_workers`` > 1 the episodes run in that many processes (one
    thread each); an episode is the same wherever it runs (its draws and the policy's noise are
    seeded by the scene). Returns the round's rollout summary (outcomes, steps, fraction the
    operator executed)."""
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workers import process_pool, resolve_workers

    beta = s.betas[k - 1]
    spec = (str(checkpoint), dict(env_spec), dict(labeller), beta, s.device, s.seed, s.max_steps, k)
    t0 = time.perf_counter()
    with ReplayBuffer.open(buffer_path, mode="a") as buf:
        recorded = _round_seeds_recorded(buf, k)
        todo = [seed for seed in round_seeds(s, k) if seed not in recorded]
        bar = _bar(None, f"round {k} rollouts (beta {beta:g})", s.progress, total=len(todo))
        n_workers = min(resolve_workers(s.rollout_workers, error=DaggerError), len(todo))

        def append(labelled) -> None:
            if labelled is not None:
                episode, meta = labelled
                buf.add_episode({key: v for key, v in episode.items() if key in buf.keys}, meta=meta)
            bar.update(1)

        try:
            if todo and n_workers <= 1:
                _init_rollout_worker(*spec, threads=None)
                for seed in todo:
                    append(_rollout_seed(seed))
            elif todo:
                with process_pool(n_workers, _init_rollout_worker, spec) as pool:
                    futures = [pool.submit(_rollout_seed, seed) for seed in todo]
                    try:
                        for fut in futures:   # in seed order: the buffer's order does not depend on timing
                            append(fut.result())
                    finally:
                        for fut in futures:
                            fut.cancel()
        finally:
            bar.close()
            _close_rollout_worker()
        summary = rollout_summary(buf, k)
    return {**summary, "beta": beta, "wall_s": time.perf_counter() - t0, "workers": max(1, n_workers)}


_ROLLOUT: dict[str, Any] = {}
"""The environment and mixture agent of this process's rollouts (a worker's, or the caller's)."""


def _init_rollout_worker(checkpoint: str, env_spec: dict, labeller: dict, beta: float, device: str,
                         seed: int, max_steps: int | None, k: int, threads: int | None = 1) -> None:
    """Build this process's environment and :class:`~forcediff.dagger.mixture.MixtureAgent`
    (the policy of ``checkpoint`` unless β = 1); ``threads``: the worker's math threads (None:
    leave the caller's)."""
    from forcediff.collect import build
    from forcediff.dagger.mixture import MixtureAgent
    from forcediff.workers import set_worker_threads
    from forcediff.workspace.evaluate import policy_agent

    if threads is not None:
        set_worker_threads(threads)
    policy = None if beta >= 1.0 else policy_agent(checkpoint, device=device, seed=seed)
    _ROLLOUT.update(env=build(env_spec), agent=MixtureAgent(policy, build(labeller), beta, seed=seed),
                    checkpoint=checkpoint, beta=beta, max_steps=max_steps, round=k)


def _rollout_seed(seed: int) -> tuple[dict, dict] | None:
    """One labelled episode on scene ``seed`` with this process's agent: ``(episode, meta)``
    (the episode's actions are the operator's labels), or None when it recorded no step."""
    from forcediff.dagger.mixture import labelled_episode
    from forcediff.rollout import run_episode

    env, agent = _ROLLOUT["env"], _ROLLOUT["agent"]
    result = run_episode(env, agent, seed=seed, record=True, max_steps=_ROLLOUT["max_steps"])
    if result.n_steps == 0:
        return None
    mine = agent.by_operator[: result.n_steps]
    meta = {**result.meta, "collection": COLLECTION, "round": _ROLLOUT["round"], "beta": _ROLLOUT["beta"],
            "agent": agent.operator.name, "agent_version": str(agent.operator.version),
            "executed_by": agent.name, "policy_checkpoint": _ROLLOUT["checkpoint"],
            "operator_fraction": float(mine.mean())}
    return labelled_episode(result, agent), meta


def _close_rollout_worker() -> None:
    """Close this process's rollout environment (when it built one)."""
    env = _ROLLOUT.pop("env", None)
    _ROLLOUT.clear()
    close = getattr(env, "close", None)
    if close is not None:
        close()


def _round_seeds_recorded(buf, k: int) -> set[int]:
    """Seeds of round ``k``'s episodes already in ``buf``."""
    metas = (buf.episode_meta(i) for i in range(buf.n_episodes))
    return {int(m["seed"]) for m in metas if m.get("collection") == COLLECTION and m.get("round") == k}


def rollout_summary(buf, k: int) -> dict:
    """Round ``k``'s episodes in ``buf``: count, outcomes, steps, operator-executed fraction."""
    metas = [buf.episode_meta(i) for i in range(buf.n_episodes)]
    mine = [m for m in metas if m.get("collection") == COLLECTION and m.get("round") == k]
    outcomes: dict[str, int] = {}
    for m in mine:
        outcomes[m["outcome"]] = outcomes.get(m["outcome"], 0) + 1
    steps = sum(int(m["length"]) for m in mine)
    frac = sum(m["operator_fraction"] * int(m["length"]) for m in mine) / steps if steps else math.nan
    return {"episodes": len(mine), "outcomes": outcomes, "labelled_steps": steps,
            "operator_fraction": frac, "buffer_episodes": len(metas)}
