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
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from forcediff.data.aux_target import AUX_TARGET_KEY, AUX_VALID_KEY
from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION, ablation_name, check_dropout
from forcediff.task import DEFAULT_ENV
from forcediff.workers import resolve_device
from forcediff.workspace.checkpoint import (
    CheckpointError,
    build_policy,
    link_checkpoint,
    load_checkpoint,
    load_policy,
    remove_stale_temp,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from forcediff.workspace.config import ConfigError, MissingPathError, TaskConfig, TrainConfig, validate_config
from forcediff.workspace.resume import (
    check_resumed_dataset,
    dataset_content_id,
    reconcile_best,
    write_json_atomic,
)

CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.pt"
BEST = "best.pt"
BEST_EXPORT = "best"
"""The lowest-validation-loss policy (EMA weights), pickle-free: ``checkpoints/best/``
(config.json + model.safetensors, :func:`forcediff.save_policy`)."""
SUMMARY = "summary.json"
RESOLVED_CONFIG = "config.yaml"
PAPER_CPU_STEP_S = 9.0
"""Seconds per paper-scale training step (batch 64, fp32, 330 M parameters) measured on the
2-core development CPU; quoted in the CPU warning until the run's own steps are timed."""


_LOG = logging.getLogger("forcediff.train")


def log(msg: str, rank: int = 0) -> None:
    """Log ``msg`` (INFO, logger ``forcediff.train``) from rank 0 only (every rank when ``rank``
    is None); under train.py Hydra sends it to the console and ``<run dir>/train.log``."""
    if rank == 0 or rank is None:
        _LOG.info(msg)


# ----------------------------------------------------------------------------- paths
def original_cwd() -> Path:
    """The directory train.py was started from (Hydra's original cwd when inside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            from hydra.utils import get_original_cwd

            return Path(get_original_cwd())
    except Exception:
        pass
    return Path.cwd()


def resolve_path(p: str | os.PathLike) -> Path:
    """Resolve a config path against the original working directory."""
    p = Path(os.path.expanduser(str(p)))
    return p if p.is_absolute() else (original_cwd() / p)


def hydra_run_dir() -> Path | None:
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            return Path(HydraConfig.get().runtime.output_dir)
    except Exception:
        pass
    return None


# ----------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    """Process layout: single process (world_size 1) or one torchrun rank."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def broadcast_object(self, obj: Any) -> Any:
        if not self.enabled:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def all_gather_object(self, obj: Any) -> list:
        if not self.enabled:
            return [obj]
        out: list = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def mean(self, total: float, count: float) -> float:
        """Global mean of per-rank sums ``total`` over per-rank counts ``count``."""
        if self.enabled:
            t = torch.tensor([total, count], dtype=torch.float64)
            if self.device.type == "cuda":
                t = t.to(self.device)
            torch.distributed.all_reduce(t)
            total, count = float(t[0]), float(t[1])
        return total / max(count, 1.0)


def init_distributed(c: TrainConfig) -> Dist:
    """Start the process group when launched by torchrun (``WORLD_SIZE`` > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(c.training.device, local)
    if world > 1 and not torch.distributed.is_initialized():
        backend = c.distributed.backend
        if backend == "auto":
            backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        torch.distributed.init_process_group(
            backend=backend, timeout=datetime.timedelta(seconds=c.distributed.timeout_s))
    return Dist(rank=rank, world_size=world, local_rank=local, device=device)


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


# ----------------------------------------------------------------------------- dataset
def _collect(path: Path, task: TaskConfig) -> None:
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
        _collect(path, c.task)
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


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN has native bf16 kernels on the running CPU (AVX-512 BF16 or AMX); without them
    bf16 autocast is a slowdown, not a speed-up."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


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


# ----------------------------------------------------------------------------- schedule
def cosine_with_warmup(warmup: int, total: int):
    """LR multiplier: linear warm-up over ``warmup`` steps, then half a cosine to 0 at ``total``
    (diffusers' ``get_cosine_schedule_with_warmup``)."""

    def f(step: int) -> float:
        if step < warmup:
            return float(step) / float(max(1, warmup))
        progress = float(step - warmup) / float(max(1, total - warmup))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))

    return f


def make_optimizer(params, training) -> torch.optim.AdamW:
    """The training recipe's AdamW (lr, betas, weight decay of ``training``, a TrainingConfig).

    ``training.fused_optimizer`` selects torch's fused implementation: the same AdamW update,
    computed in one kernel per step instead of a chain of per-tensor passes (much less
    optimiser time per step at the paper's scale; docs/benchmarks.md has measurements).
    """
    return torch.optim.AdamW(params, lr=training.lr, betas=tuple(training.betas),
                             weight_decay=training.weight_decay,
                             fused=True if training.fused_optimizer else None)


def make_scheduler(optimizer, c: TrainConfig, total_steps: int):
    if c.training.lr_scheduler == "constant":
        warm = c.training.lr_warmup_steps
        fn = (lambda s: min(1.0, float(s) / max(1, warm)))  # noqa: E731
    else:
        fn = cosine_with_warmup(c.training.lr_warmup_steps, total_steps)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


# ----------------------------------------------------------------------------- helpers
def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names and bytes): equal digests = equal weights."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def shape_metadata(policy) -> dict[str, Any]:
    from forcediff.schema import ALL_FIELDS, HORIZON, N_ACTION_STEPS, N_OBS_STEPS

    return {"fields": {k: list(f.shape) for k, f in ALL_FIELDS.items()},
            "horizon": int(getattr(policy, "horizon", HORIZON)),
            "n_obs_steps": int(getattr(policy, "n_obs_steps", N_OBS_STEPS)),
            "n_action_steps": int(getattr(policy, "n_action_steps", N_ACTION_STEPS))}


class WandbLogger:
    """wandb on rank 0 (``logging.mode`` disabled | offline | online); a no-op elsewhere."""

    def __init__(self, c: TrainConfig, cfg: DictConfig, run_dir: Path, enabled: bool,
                 run_id: str | None):
        self.run = None
        if not enabled or c.logging.mode == "disabled":
            return
        import wandb

        os.environ.setdefault("WANDB_SILENT", "true")
        self.run = wandb.init(
            project=c.logging.project, entity=c.logging.entity, group=c.logging.group,
            name=c.logging.name or run_dir.name, tags=list(c.logging.tags), mode=c.logging.mode,
            dir=str(run_dir), id=run_id, resume="allow",
            config=OmegaConf.to_container(cfg, resolve=True))

    @property
    def run_id(self) -> str | None:
        return None if self.run is None else self.run.id

    def log(self, data: dict[str, float], step: int) -> None:
        if self.run is not None:
            self.run.log(data, step=step)

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()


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


def _run_dir(c: TrainConfig, dist: Dist) -> Path:
    if dist.is_main:
        if c.run_dir is not None:
            run_dir = resolve_path(c.run_dir)
        else:
            run_dir = hydra_run_dir() or resolve_path(
                f"outputs/train/{time.strftime('%Y-%m-%d/%H-%M-%S')}")
        run_dir.mkdir(parents=True, exist_ok=True)
        run_dir = run_dir.resolve()
    else:
        run_dir = None
    return Path(dist.broadcast_object(str(run_dir) if run_dir else None))


@dataclass
class TrainingRun:
    """Everything one training job holds while it runs (built by :func:`_setup`)."""

    cfg: DictConfig
    c: TrainConfig
    dist: Dist
    run_dir: Path
    name: str
    modalities: dict[str, bool]
    resolved_yaml: str
    policy: Any
    data_path: Path
    buffer: Any
    train_eps: list[int]
    val_eps: list[int]
    val_data: Any
    normalizer: Any
    batches: Any
    steps_per_epoch: int
    total_steps: int
    optimizer: Any
    scheduler: Any
    ema: Any
    model: torch.nn.Module
    paper_on_cpu: bool
    epoch0: int = 0
    global_step: int = 0
    best_val: float = math.inf
    wandb_id: str | None = None
    history: list = field(default_factory=list)
    """Per-epoch metrics of every epoch trained so far, earlier calls' included (restored on resume)."""
    earlier_wall_s: float | None = 0.0
    """Training wall (s) of the calls before this one; None when resumed from a checkpoint that
    did not record it."""
    t_start: float = field(default_factory=time.perf_counter)
    resumed: dict | None = None
    """The checkpoint ``resume=true`` continues (checked against this config and dataset), or None."""
    dataset_id: str = ""
    """:func:`~forcediff.workspace.resume.dataset_content_id` of the episodes used."""
    resumes: list = field(default_factory=list)
    """Every resume of this run so far: ``{"epoch": E, "changed": {key: [old, new]}}``."""

    def training_wall_s(self) -> float | None:
        """Wall seconds of training so far, over every call of this run (None: unknown)."""
        if self.earlier_wall_s is None:
            return None
        return self.earlier_wall_s + time.perf_counter() - self.t_start

    @property
    def ckpt_dir(self) -> Path:
        return self.run_dir / CHECKPOINT_DIR

    @property
    def eval_policy(self):
        """The policy validation, evaluation and the best export use (EMA weights when on)."""
        return self.ema.averaged_model if self.ema is not None else self.policy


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


def _setup(cfg: DictConfig, c: TrainConfig, dist: Dist) -> TrainingRun:
    """Run directory, policy (built first: a wrong argument fails before any data work), data,
    normaliser, optimiser, schedule, EMA and the (DDP-wrapped) loss module, in that order."""
    from forcediff.data.normalizer import Normalizer
    from forcediff.model.ema import EMAModel
    from forcediff.model.pretrained import record_init

    run_dir = _run_dir(c, dist)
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
        if dist.is_main:
            (run_dir / RESOLVED_CONFIG).write_text(resolved_yaml)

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


def load_for_resume(run_dir: Path, cfg: DictConfig, dist: Dist) -> tuple[dict, dict]:
    """Read ``run_dir/checkpoints/latest.pt`` for ``resume=true`` (temp files of an interrupted
    save removed first) and check this config against the stored one
    (:func:`forcediff.workspace.resume.check_resumed_config`); returns the checkpoint and the
    allowed changes ``{key: [old, new]}`` (logged)."""
    from forcediff.workspace.checkpoint import stored_config
    from forcediff.workspace.resume import check_resumed_config

    ckpt_dir = run_dir / CHECKPOINT_DIR
    latest = ckpt_dir / LATEST
    if dist.is_main:
        for p in remove_stale_temp(latest) + remove_stale_temp(ckpt_dir / BEST):
            log(f"resume: removed {p.name}, left by a save that was interrupted")
    if not latest.exists():
        raise CheckpointError(f"resume=true but {latest} does not exist; give the run to continue "
                              "with run_dir=PATH (its checkpoints/latest.pt is read)")
    ck = load_checkpoint(latest, map_location=dist.device)
    changed = check_resumed_config(stored_config(ck, latest), OmegaConf.to_container(cfg, resolve=True),
                                   str(latest))
    for k, (old, new) in changed.items():
        log(f"resume: {k} changes from {old!r} to {new!r} (recorded in the checkpoint and summary.json)",
            dist.rank)
    return ck, changed


def _resume(run: TrainingRun) -> None:
    """Continue ``checkpoints/latest.pt`` exactly: weights, EMA, optimiser, schedule, progress,
    sampler position and every rank's RNG state (or reseed when the world size changed)."""
    dist, latest, ck = run.dist, run.ckpt_dir / LATEST, run.resumed
    if dict(ck["modalities"]) != run.modalities:
        raise CheckpointError(f"resume: {latest} was trained with modalities {dict(ck['modalities'])}, "
                              f"this run asks for {run.modalities} (+ablation={run.name})")
    try:
        run.policy.load_state_dict(ck["model"])
    except RuntimeError as err:
        raise CheckpointError(f"resume: the weights in {latest} do not fit the policy this config "
                              f"builds: {str(err).splitlines()[0][:300]}") from err
    if run.ema is not None and ck.get("ema_model") is not None:
        run.ema.averaged_model.load_state_dict(ck["ema_model"])
        run.ema.load_state_dict(ck["ema_state"])
    run.optimizer.load_state_dict(ck["optimizer"])
    run.scheduler.load_state_dict(ck["lr_scheduler"])
    prog = ck["progress"]
    run.epoch0, run.global_step = int(prog["epoch"]), int(prog["global_step"])
    run.best_val = float(prog["best_val_loss"])
    run.history = [dict(h) for h in prog.get("history", [])]
    wall = prog.get("training_wall_s", None if run.epoch0 else 0.0)
    run.earlier_wall_s = None if wall is None else float(wall)
    run.wandb_id = ck.get("wandb_run_id")
    if "sampler" in prog:
        try:
            run.batches.load_state_dict(prog["sampler"])  # same windows, batch size and world size
        except (ValueError, KeyError) as err:
            raise CheckpointError(f"resume: the sampler position in {latest} does not fit this run's data: "
                                  f"{err}") from None
    if dist.is_main:
        reconcile_best(run.ckpt_dir, ck, BEST, BEST_EXPORT, LATEST,
                       lambda path, best: export_best(load_policy(path), run.ckpt_dir / BEST_EXPORT, run.cfg,
                                                      best), log)
    rngs = ck["rng"]
    if len(rngs) == dist.world_size:
        set_rng_state(rngs[dist.rank])
    else:
        log(f"resume: checkpoint has RNG states of {len(rngs)} ranks, this run has "
            f"{dist.world_size}: reseeding (not bit-exact)", dist.rank)
        torch.manual_seed(run.c.seed + 7919 * (dist.rank + 1) + run.epoch0)
    run.resumed = None   # its tensors are loaded: do not hold a second copy while training
    log(f"resumed from {latest} at epoch {run.epoch0} (step {run.global_step})", dist.rank)


def _init_from(run: TrainingRun, path: Path) -> None:
    """``training.init_from``: the weights (EMA weights of a ``.pt`` or an export) and the
    normaliser of ``path`` become this new run's starting point, for the trained and the EMA
    copy alike; the optimiser, schedule and step count start afresh. The path is in the run's
    saved config."""
    from forcediff.workspace.export import load_policy

    source = load_policy(path, device=run.dist.device)
    if dict(getattr(source, "modalities", {})) != run.modalities:
        raise CheckpointError(f"training.init_from: {path} was trained with modalities "
                              f"{dict(source.modalities)}, this run asks for {run.modalities} "
                              f"(+ablation={run.name})")
    try:
        run.policy.load_state_dict(source.state_dict())
    except RuntimeError as err:
        raise CheckpointError(f"training.init_from: the weights in {path} do not fit the policy this "
                              f"config builds: {str(err).splitlines()[0][:300]}") from err
    if run.ema is not None:
        run.ema.averaged_model.load_state_dict(source.state_dict())
    run.normalizer.load_state_dict(source.normalizer.state_dict())
    log(f"initialised from {path} (its weights and normaliser)", run.dist.rank)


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


def checkpoint_payload(run: TrainingRun, epoch: int, metrics: dict[str, float], rngs: list,
                       wandb_run_id: str | None) -> dict:
    """What ``latest.pt`` / ``best.pt`` hold after ``epoch`` epochs (plain data only)."""
    from forcediff.model.pretrained import encoder_records

    ema = run.ema
    return {
        "config_yaml": run.resolved_yaml, "modalities": run.modalities,
        "model": run.policy.state_dict(),
        "ema_model": ema.averaged_model.state_dict() if ema is not None else None,
        "ema_state": ema.state_dict() if ema is not None else None,
        "normalizer": run.normalizer.state_dict(),
        "optimizer": run.optimizer.state_dict(), "lr_scheduler": run.scheduler.state_dict(),
        "shapes": shape_metadata(run.policy), "rng": rngs,
        "encoder_init": encoder_records(run.policy),
        "progress": {"epoch": epoch + 1, "global_step": run.global_step, "best_val_loss": run.best_val,
                     "sampler": {**run.batches.state_dict(), "epoch": epoch + 1, "position": 0},
                     "history": [dict(h) for h in run.history], "training_wall_s": run.training_wall_s(),
                     "resumes": run.resumes},
        "metrics": {k: float(v) for k, v in metrics.items()},
        "forcediff_version": _version(), "torch_version": str(torch.__version__),
        "wandb_run_id": wandb_run_id,
        "dataset": {"path": str(run.data_path), "train_episodes": run.train_eps, "val_episodes": run.val_eps,
                    "content_id": run.dataset_id},
    }


def _save_checkpoints(run: TrainingRun, epoch: int, metrics: dict[str, float], logger: "WandbLogger",
                      want_latest: bool, improved: bool) -> None:
    """``latest`` (when due), ``best`` (when the validation loss improved; a link to latest
    when both are written) and the pickle-free best export; the RNG states come from every rank."""
    rngs = run.dist.all_gather_object(rng_state())
    if not run.dist.is_main:
        return
    payload = checkpoint_payload(run, epoch, metrics, rngs, logger.run_id)
    ckpt_dir = run.ckpt_dir
    if want_latest:
        save_checkpoint(payload, ckpt_dir / LATEST)
    if improved and want_latest:
        link_checkpoint(ckpt_dir / LATEST, ckpt_dir / BEST)  # same bytes, written once
    elif improved:
        save_checkpoint(payload, ckpt_dir / BEST)
    if improved:
        export_best(run.eval_policy, ckpt_dir / BEST_EXPORT, run.cfg, payload)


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
    the summary last. See the module docstring for the order of work."""
    t_start = time.perf_counter()
    run = _setup(cfg, c, dist)
    run.t_start = t_start   # a call's training wall includes its set-up (and a resume's checks)
    if c.resume:
        _resume(run)
    else:
        seed_everything(c.seed + 7919 * (dist.rank + 1))
        if c.training.init_from:
            _init_from(run, resolve_path(c.training.init_from))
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
            _save_checkpoints(run, epoch, metrics, logger, want_latest, improved)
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


def export_best(policy, path: Path, cfg: DictConfig, payload: dict) -> Path:
    """Write the best policy as an export folder (float32, the training task's env block and
    the epoch / step / validation loss as provenance)."""
    from forcediff.workspace.export import save_policy

    env = OmegaConf.select(cfg, "task.env")
    env = OmegaConf.to_container(env, resolve=True) if env is not None else None
    prog = payload["progress"]
    weights = "ema" if payload.get("ema_model") is not None else "model"
    return save_policy(policy, path, env=env, weights=weights,
                       source={"epoch": prog["epoch"], "global_step": prog["global_step"],
                               "val_loss": float(prog["best_val_loss"]), "run_dir": str(path.parent.parent)})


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


def _version() -> str:
    from forcediff.version import __version__

    return __version__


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
            _collect(path, task)
