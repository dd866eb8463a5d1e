"""The training driver behind ``python train.py +ablation=NAME``: data, loop, validation,
checkpoints, exact resume, DDP and wandb, top to bottom.

Order of work (each step fails early with a message naming the key or file at fault):

1. validate the config (:func:`forcediff.workspace.config.validate_config`);
2. start ``torch.distributed`` when launched by ``torchrun`` (gloo on CPU, NCCL on CUDA);
3. pick the run directory (rank 0's, shared with every rank) and save the resolved config;
4. build the policy from its ``_target_`` block (a wrong argument fails here, in seconds);
5. make sure the dataset exists: the simulator's is collected with the expert on first use, by
   rank 0 only, under a file lock, while the other ranks wait at a barrier; a missing real
   dataset is an error naming its path;
6. split episodes into train/validation, fit the normaliser on the training episodes;
7. train: AdamW (fused) + cosine schedule with warm-up, EMA, optional bf16 autocast and
   torch.compile, a tqdm bar per epoch; validation loss on the held-out episodes; ``latest``
   and ``best`` checkpoints;
   optional closed-loop rollouts on held-out scenes every ``training.eval_every`` epochs
   (:mod:`forcediff.workspace.train_eval`);
8. write ``summary.json`` (losses, timings, the episodes trained on, per-rank weight digests).

The steps are here; their helpers live beside it, one job each: the data
(:mod:`~forcediff.workspace.training_data`), checkpoints and resume
(:mod:`~forcediff.workspace.train_checkpoints`), the optimiser and schedule
(:mod:`~forcediff.workspace.optim`), the process layout (:mod:`~forcediff.workspace.distributed`),
what a run holds (:mod:`~forcediff.workspace.training_run`), wandb
(:mod:`~forcediff.workspace.wandb_logger`) and paths and the log
(:mod:`~forcediff.workspace.run_context`).
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from forcediff.data.aux_target import AUX_TARGET_KEY, AUX_VALID_KEY
from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION, ablation_name, check_dropout
from forcediff.task import DEFAULT_ENV
from forcediff.workspace.checkpoint import build_policy, stored_config
from forcediff.workspace.config import TaskConfig, TrainConfig, validate_config
from forcediff.workspace.distributed import Dist, init_distributed
from forcediff.workspace.optim import make_optimizer, make_scheduler
from forcediff.workspace.resume import (
    check_resumed_dataset,
    check_resumed_records,
    dataset_content_id,
    write_json_atomic,
)
from forcediff.workspace.run_context import hydra_run_dir, log, resolve_path
from forcediff.workspace.run_lock import RunDirBusy, run_dir_lock
from forcediff.workspace.train_checkpoints import init_from, load_for_resume, resume_run, save_checkpoints
from forcediff.workspace.training_data import (
    aux_target_labels,
    check_sim_demo_count,
    check_zero_filled,
    collect_task_dataset,
    dataset_ready,
    demos_wanted,
    ensure_task_dataset,
    episodes_note,
    frozen_features,
    iter_limited,
    make_datasets,
    normalizer_source,
    select_episodes,
    split_train_val,
    training_steps,
)
from forcediff.workspace.training_run import (
    BEST,
    BEST_EXPORT,
    CHECKPOINT_DIR,
    LATEST,
    RESOLVED_CONFIG,
    SUMMARY,
    TrainingRun,
)
from forcediff.workspace.wandb_logger import WandbLogger

PAPER_CPU_STEP_S = 9.0
"""Seconds per paper-scale training step (batch 64, fp32, 330 M parameters) measured on the
2-core development CPU; quoted in the CPU warning until the run's own steps are timed."""


class LossModule(torch.nn.Module):
    """``forward(batch) = policy.compute_losses(batch)`` (the dict with ``"loss"`` and its
    parts), so DDP can wrap the loss computation; with ``modality_dropout``
    (``training.modality_dropout``) the loss hides modalities per sample at random (only the
    training loss: validation calls the policy directly)."""

    def __init__(self, policy: torch.nn.Module, modality_dropout=None):
        super().__init__()
        self.policy = policy
        self.modality_dropout = check_dropout(modality_dropout)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.modality_dropout is None:
            return self.policy.compute_losses(batch)
        return self.policy.compute_losses(batch, modality_dropout=self.modality_dropout)


# ----------------------------------------------------------------------------- helpers
def cpu_has_native_bf16() -> bool:
    """Whether oneDNN has native bf16 kernels on the running CPU (AVX-512 BF16 or AMX); without them
    bf16 autocast is a slowdown, not a speed-up."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names and bytes): equal digests = equal weights."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


# ----------------------------------------------------------------------------- main
def train(cfg: DictConfig) -> float:
    """Run one training job from a composed config; returns the best validation loss (or the
    last training loss when nothing is held out). See the module docstring for the steps."""
    c = validate_config(cfg)
    check_sim_demo_count(c.task, resolve_path(c.task.dataset_path))
    threads = torch.get_num_threads()
    if c.training.num_threads is not None:
        torch.set_num_threads(c.training.num_threads)
    dist = init_distributed(c)
    try:
        return _train(cfg, c, dist)
    finally:
        torch.set_num_threads(threads)
        if dist.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _run_dir(c: TrainConfig, dist: Dist, held: ExitStack) -> Path:
    """The run directory, created; the main rank holds its lock (:mod:`forcediff.workspace.run_lock`)
    until ``held`` closes, so a second training of the same run dir fails at once."""
    if dist.is_main:
        if c.run_dir is not None:
            run_dir = resolve_path(c.run_dir)
        else:
            run_dir = hydra_run_dir() or resolve_path(
                f"outputs/train/{time.strftime('%Y-%m-%d/%H-%M-%S')}")
        run_dir.mkdir(parents=True, exist_ok=True)
        run_dir = run_dir.resolve()
        busy = None
        try:
            held.enter_context(run_dir_lock(run_dir))
        except RunDirBusy as e:
            busy = str(e)
    else:
        run_dir = busy = None
    run_dir, busy = dist.broadcast_object((str(run_dir) if run_dir else None, busy))
    if busy:                 # every rank stops, not only the main one
        raise RunDirBusy(busy)
    return Path(run_dir)


def _warn_about_device(c: TrainConfig, dist: Dist, name: str, paper_on_cpu: bool) -> None:
    """The start-up warnings: bf16 on a CPU without native bf16, paper scale on a CPU."""
    if c.training.bf16 and dist.device.type == "cpu" and not cpu_has_native_bf16():
        log("training.bf16=true on a CPU without native bf16 (no AVX-512 BF16 / AMX): its bf16 "
            "convolutions run a reference kernel tens of times slower than fp32; set "
            "training.bf16=false on this machine", dist.rank)
    if paper_on_cpu:
        log(f"paper scale on a CPU-only machine: {c.training.num_epochs} epochs of batch "
            f"{c.data.batch_size} with the paper-size UNet take days here (about {PAPER_CPU_STEP_S:.0f} s "
            "per step on a 2-core CPU; the expected duration follows once the dataset is loaded). "
            f"For a CPU run use scale=smoke: python train.py +ablation={name} scale=smoke", dist.rank)


def _setup(cfg: DictConfig, c: TrainConfig, dist: Dist, held: ExitStack) -> TrainingRun:
    """Run directory (locked until ``held`` closes), policy (built first: a wrong argument fails
    before any data work), data, normaliser, optimiser, schedule, EMA and the (DDP-wrapped) loss
    module, in that order."""
    from forcediff.data.normalizer import Normalizer
    from forcediff.model.ema import EMAModel
    from forcediff.model.pretrained import record_init

    run_dir = _run_dir(c, dist, held)
    name = ablation_name(OmegaConf.to_container(cfg.modalities))
    modalities = dict(ABLATIONS[name])
    if cfg.policy.get("mask_input", False):   # the modality-dropout policy
        name = DROPOUT_ABLATION
    resolved_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    resumed, changed = load_for_resume(run_dir, cfg, dist) if c.resume else (None, {})
    if dist.is_main and resumed is None:   # a resume writes it once its checks have passed
        (run_dir / RESOLVED_CONFIG).write_text(resolved_yaml)
    log(f"ablation {name} {modalities}, scale {c.scale_name}, task {c.task.name}, device {dist.device}, "
        f"world size {dist.world_size}, run dir {run_dir}", dist.rank)
    paper_on_cpu = c.scale_name == "paper" and dist.device.type == "cpu"
    _warn_about_device(c, dist, name, paper_on_cpu)

    torch.manual_seed(c.seed)
    policy = build_policy(cfg.policy, modalities)
    if record_init(cfg.policy, policy):   # pretrained encoders: the stored config names their weights
        resolved_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        if dist.is_main and resumed is None:
            (run_dir / RESOLVED_CONFIG).write_text(resolved_yaml)
    if resumed is not None:   # the same weight files as when the run started
        latest = run_dir / CHECKPOINT_DIR / LATEST
        check_resumed_records(stored_config(resumed, latest), OmegaConf.to_container(cfg, resolve=True),
                              str(latest))

    data_path, buffer, episodes, dataset_id = _open_training_data(c, dist, modalities, run_dir, resumed)
    if dist.is_main and resumed is not None:   # the config and the data are the checkpoint's
        (run_dir / RESOLVED_CONFIG).write_text(resolved_yaml)
    train_eps, val_eps = split_train_val(episodes, c)
    log(f"dataset {data_path}: {len(episodes)} episodes used of {buffer.n_episodes} "
        f"({len(train_eps)} train, {len(val_eps)} validation){episodes_note(buffer, episodes, c)}",
        dist.rank)
    extra = aux_target_labels(buffer, c, dist) if getattr(policy, "aux_head", None) is not None else None
    if extra is not None:
        policy.set_aux_label_stats(*training_steps(buffer, train_eps, extra[AUX_TARGET_KEY],
                                                   extra[AUX_VALID_KEY]))
    feats, cached = frozen_features(policy, buffer, data_path, dist, c.logging.progress_bar)
    extra = {**(extra or {}), **feats} or None
    train_data, val_data = make_datasets(buffer, train_eps, val_eps, policy, c.data.in_memory, extra,
                                         pad_after=c.data.pad_after, skip_keys=cached)
    normalizer = Normalizer().fit(normalizer_source(buffer, train_eps, policy, pad_after=c.data.pad_after))
    policy.set_normalizer(normalizer)
    policy.to(dist.device)

    batches = train_data.batches(c.data.batch_size, shuffle=True, seed=c.seed, rank=dist.rank,
                                 world_size=dist.world_size)
    steps_per_epoch = len(batches)
    if c.training.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, c.training.max_steps_per_epoch)
    total_steps = steps_per_epoch * c.training.num_epochs
    if paper_on_cpu:
        log(f"expected duration on this machine's CPU: {total_steps} steps x ~{PAPER_CPU_STEP_S:.0f} s = "
            f"{total_steps * PAPER_CPU_STEP_S / 3600:.0f} h (a GPU needs hours); consider scale=smoke",
            dist.rank)
    optimizer = make_optimizer(policy.parameters(), c.training)
    scheduler = make_scheduler(optimizer, c, total_steps)
    e = c.training.ema
    ema = EMAModel(policy, power=e.power, max_value=e.max_value, min_value=e.min_value,
                   inv_gamma=e.inv_gamma, update_after_step=e.update_after_step) if e.enabled else None
    if c.training.compile:            # after the EMA copy (which stays eager, for validation)
        policy.compile_networks()
    model: torch.nn.Module = LossModule(policy, c.training.modality_dropout.as_dict())
    if dist.enabled:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
            find_unused_parameters=c.distributed.find_unused_parameters)
    run = TrainingRun(cfg, c, dist, run_dir, name, modalities, resolved_yaml, policy, data_path, buffer,
                      train_eps, val_eps, val_data, normalizer, batches, steps_per_epoch, total_steps,
                      optimizer, scheduler, ema, model, paper_on_cpu, resumed=resumed, dataset_id=dataset_id)
    if resumed is not None:
        prog = resumed["progress"]
        run.resumes = [dict(r) for r in prog.get("resumes", [])] + [{"epoch": int(prog["epoch"]),
                                                                       "changed": changed}]
    return run


def _open_training_data(c: TrainConfig, dist: Dist, modalities: dict, run_dir: Path,
                        resumed: dict | None) -> tuple[Path, Any, list[int], str]:
    """The task's dataset (collected first if missing), the episodes the config selects and
    their content id; a resume refuses a dataset other than its checkpoint's.

    Returns:
        ``(path, buffer opened read-only, episode indices, content id)``.
    """
    from forcediff.data.replay_buffer import ReplayBuffer

    data_path = ensure_task_dataset(c, dist)
    buffer = ReplayBuffer.open(data_path, mode="r")
    episodes = select_episodes(buffer, c)
    check_zero_filled(buffer, episodes, modalities)
    dataset_id = dataset_content_id(buffer, episodes)
    if resumed is not None and not check_resumed_dataset(resumed.get("dataset"), dataset_id, data_path,
                                                         str(run_dir / CHECKPOINT_DIR / LATEST)):
        log("resume: the checkpoint predates dataset content ids; the dataset is not compared", dist.rank)
    return data_path, buffer, episodes, dataset_id


def _train_epoch(run: TrainingRun, epoch: int, logger: "WandbLogger",
                 measured_eta: bool) -> tuple[float, bool, dict[str, float]]:
    """One epoch of optimiser steps; returns (mean training loss over all ranks, whether the
    paper-scale duration has been measured and logged, the means of the loss's parts when the
    policy has more than one: ``{"train_aux_loss": ...}`` with ``policy.aux_target``)."""
    c, dist = run.c, run.dist
    run.model.train()
    total, count = 0.0, 0
    aux_total = 0.0
    run.batches.set_epoch(epoch)
    bar = _progress(iter_limited(run.batches, run.steps_per_epoch), run.steps_per_epoch,
                    f"epoch {epoch + 1}/{c.training.num_epochs}", c.logging.progress_bar and dist.is_main)
    t_epoch = time.perf_counter()
    for i, batch in enumerate(bar):
        batch = to_device(batch, dist.device)
        parts = run.model(batch)  # bf16 autocast inside the policy when training.bf16 (train_bf16)
        loss = parts["loss"]
        run.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.training.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(run.policy.parameters(), c.training.grad_clip_norm)
        run.optimizer.step()
        run.scheduler.step()
        if run.ema is not None:
            run.ema.step(run.policy)
        run.global_step += 1
        lv = float(loss.detach())
        total, count = total + lv, count + 1
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{lv:.4f}", lr=f"{run.scheduler.get_last_lr()[0]:.2e}")
        logged = {"train/loss": lv, "train/lr": run.scheduler.get_last_lr()[0]}
        if "aux_loss" in parts:
            av = float(parts["aux_loss"].detach())
            aux_total += av
            logged["train/aux_loss"] = av
        logger.log(logged, run.global_step)
        if not measured_eta and dist.is_main and i == 4 and run.paper_on_cpu:
            per = (time.perf_counter() - t_epoch) / 5
            log(f"measured {per:.2f} s per step: the {run.total_steps} steps of this run need about "
                f"{per * run.total_steps / 3600:.1f} h on this machine (scale=smoke runs in minutes)")
            measured_eta = True
    has_aux = getattr(run.policy, "aux_head", None) is not None
    extra = {"train_aux_loss": dist.mean(aux_total, count)} if has_aux else {}
    return dist.mean(total, count), measured_eta, extra


def _write_summary(run: TrainingRun, last_train: float, val_loss: float,
                   digests: list, t_start: float) -> None:
    """``summary.json`` (rank 0): losses, timings, the episodes trained on, weight digests."""
    c, ckpt_dir = run.c, run.ckpt_dir
    outcomes = run.buffer.meta_values("outcome")
    summary = {
        "ablation": run.name, "modalities": run.modalities, "scale": c.scale_name, "seed": c.seed,
        "world_size": run.dist.world_size, "device": str(run.dist.device),
        "epochs": c.training.num_epochs, "start_epoch": run.epoch0, "global_step": run.global_step,
        "steps_per_epoch": run.steps_per_epoch, "history": run.history,
        "training_wall_s": run.training_wall_s(),
        "final_train_loss": last_train, "final_val_loss": val_loss, "best_val_loss": run.best_val,
        "dataset": str(run.data_path), "dataset_content_id": run.dataset_id, "resumes": run.resumes,
        "train_episodes": run.train_eps, "val_episodes": run.val_eps,
        "episode_outcomes": {str(i): outcomes[i] for i in run.train_eps + run.val_eps},
        "rank_weight_digests": digests, "wall_time_s": time.perf_counter() - t_start,
        "checkpoints": {k: str(ckpt_dir / f) if (ckpt_dir / f).exists() else None
                        for k, f in (("latest", LATEST), ("best", BEST), ("best_export", BEST_EXPORT))},
    }
    write_json_atomic(run.run_dir / SUMMARY, summary)
    if len(set(digests)) != 1:
        raise RuntimeError(f"DDP ranks ended with different weights: {digests}")
    log(f"done in {summary['wall_time_s']:.0f} s: final train loss {last_train:.5g}, best val loss "
        f"{run.best_val:.5g}; checkpoints in {ckpt_dir}")


def _train(cfg: DictConfig, c: TrainConfig, dist: Dist) -> float:
    """Set up, resume or seed, then epochs of training, validation, evaluation and checkpoints;
    the summary last. See the module docstring for the order of work. The run directory stays
    locked to this training until it returns or fails."""
    with ExitStack() as held:
        return _train_locked(cfg, c, dist, held)


def _train_locked(cfg: DictConfig, c: TrainConfig, dist: Dist, held: ExitStack) -> float:
    t_start = time.perf_counter()
    run = _setup(cfg, c, dist, held)
    run.t_start = t_start   # a call's training wall includes its set-up (and a resume's checks)
    if c.resume:
        resume_run(run)
    else:
        seed_everything(c.seed + 7919 * (dist.rank + 1))
        if c.training.init_from:
            init_from(run, resolve_path(c.training.init_from))
    logger = WandbLogger(c, cfg, run.run_dir, dist.is_main, run.wandb_id)
    evaluator = make_evaluator(c, run.run_dir)
    if dist.is_main:
        evaluator.start(run.epoch0)

    last = run.history[-1] if run.history else {}   # a resumed run that has nothing left to train
    last_train, val_loss = float(last.get("train_loss", math.nan)), float(last.get("val_loss", math.nan))
    measured_eta = False
    for epoch in range(run.epoch0, c.training.num_epochs):
        t_epoch = time.perf_counter()
        last_train, measured_eta, train_parts = _train_epoch(run, epoch, logger, measured_eta)
        stopping = c.training.stop_after_epoch is not None and epoch + 1 >= c.training.stop_after_epoch
        last_epoch = epoch + 1 == c.training.num_epochs
        metrics = {"epoch": epoch + 1, "train_loss": last_train, "lr": run.scheduler.get_last_lr()[0],
                   "epoch_time_s": time.perf_counter() - t_epoch, **train_parts}
        if run.val_data is not None and ((epoch + 1) % c.training.val_every == 0 or last_epoch):
            val_parts = validate_parts(run.eval_policy, run.val_data, c, dist)
            val_loss = val_parts.pop("loss")
            metrics["val_loss"] = val_loss
            metrics.update({f"val_{k}": v for k, v in val_parts.items()})
        if evaluator.due(epoch + 1, last_epoch):
            if dist.is_main:
                row = evaluator.run(run.eval_policy, epoch + 1, run.global_step, dist.device)
                metrics.update({f"eval_{k}": float(row[k]) for k in ("success_rate", "excessive_force_rate")})
                logger.log(evaluator.wandb_payload(row), run.global_step)
            dist.barrier()  # the other ranks wait while rank 0 evaluates
        run.history.append(metrics)  # after the earlier calls' epochs, when resumed
        logger.log({f"epoch/{k}": v for k, v in metrics.items()}, run.global_step)
        log(" ".join(f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items()),
            dist.rank)
        improved = "val_loss" in metrics and metrics["val_loss"] < run.best_val
        if improved:
            run.best_val = metrics["val_loss"]
        want_latest = (epoch + 1) % c.training.checkpoint_every == 0 or last_epoch or stopping
        if want_latest or improved:
            save_checkpoints(run, epoch, metrics, logger, want_latest, improved)
        if stopping and not last_epoch:
            log(f"stopping after epoch {epoch + 1} (training.stop_after_epoch); continue with "
                f"run_dir={run.run_dir} resume=true", dist.rank)
            break

    digests = dist.all_gather_object(weights_digest(run.policy))
    result = run.best_val if math.isfinite(run.best_val) else last_train
    if dist.is_main:
        _write_summary(run, last_train, val_loss, digests, t_start)
    logger.finish()
    run.buffer.close()
    return float(result)


def make_evaluator(c: TrainConfig, run_dir: Path):
    """The run's :class:`~forcediff.workspace.train_eval.TrainingEvaluator` (inactive unless
    ``training.eval_every`` is set; only rank 0 runs it)."""
    from forcediff.workspace.train_eval import TrainingEvaluator

    s = c.training.eval_scenes
    return TrainingEvaluator(run_dir, env=dict(c.task.env) if c.task.env else dict(DEFAULT_ENV),
                             every=c.training.eval_every, first_scene=s.first_scene,
                             n_scenes=s.n_scenes, max_steps=s.max_steps, video=s.video, seed=c.seed)


def seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def validate(policy, data, c: TrainConfig, dist: Dist) -> float:
    """Mean training loss over the held-out episodes, with fixed noise (its own RNG stream, so
    the training RNG is untouched and epochs are comparable): :func:`validate_parts`'s ``loss``."""
    return validate_parts(policy, data, c, dist)["loss"]


@torch.no_grad()
def validate_parts(policy, data, c: TrainConfig, dist: Dist) -> dict[str, float]:
    """Means over the held-out episodes of the policy's loss (``"loss"``, the training
    objective) and, when it has more than one part, of ``"diffusion_loss"`` and ``"aux_loss"``
    (``policy.aux_target``), with the fixed noise of :func:`validate`."""
    was_training = policy.training
    policy.eval()
    total, count = 0.0, 0
    parts_total: dict[str, float] = {}
    devices = [dist.device] if dist.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(c.seed + 104_729 + dist.rank)
        loader = data.batches(c.data.batch_size, shuffle=False, rank=dist.rank, world_size=dist.world_size)
        for batch in iter_limited(loader, c.training.val_max_batches):
            batch = to_device(batch, dist.device)
            losses = policy.compute_losses(batch)
            n = next(iter(batch.values())).shape[0]
            total, count = total + float(losses["loss"]) * n, count + n
            if "aux_loss" in losses:
                for k in ("diffusion_loss", "aux_loss"):
                    parts_total[k] = parts_total.get(k, 0.0) + float(losses[k]) * n
    policy.train(was_training)
    return {"loss": dist.mean(total, count), **{k: dist.mean(v, count) for k, v in parts_total.items()}}


def _progress(it, total: int, desc: str, enabled: bool):
    if not enabled:
        return it
    from tqdm.auto import tqdm

    return tqdm(it, total=total, desc=desc, leave=True, dynamic_ncols=True, file=sys.stderr)


# ----------------------------------------------------------------------------- multirun hook
try:
    from hydra.experimental.callback import Callback as _HydraCallback
except Exception:  # pragma: no cover
    _HydraCallback = object


class EnsureDatasetCallback(_HydraCallback):
    """Hydra callback: collect the simulator dataset once before a multirun launches its jobs.

    Skipped when the sweep varies the task or scale (then each job's file-locked
    ``ensure_dataset`` collects what it needs, still only once per dataset).
    """

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        overrides = list(config.hydra.overrides.task)
        swept = [o for o in overrides if "," in o or "range(" in o or "choice(" in o]
        if any(o.lstrip("+~").startswith(("task", "scale")) for o in swept):
            return
        if config.task.source != "sim":
            return
        resolved = OmegaConf.to_container(config.task, resolve=True)  # interpolations see the root
        task: TaskConfig = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TaskConfig), resolved))
        path = resolve_path(task.dataset_path)
        if not dataset_ready(path, demos_wanted(task)):
            log(f"multirun: collecting the dataset {path} once before the jobs start")
            collect_task_dataset(path, task)
