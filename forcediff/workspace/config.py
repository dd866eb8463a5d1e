"""Structured training configuration: the schema ``conf/config.yaml`` is checked against.

The dataclasses below are registered in Hydra's ConfigStore as ``train_schema`` and sit first
in ``conf/config.yaml``'s defaults list, so

- a mistyped key (``training.lrr=1``) or a value of the wrong type (``training.lr=fast``)
  fails while Hydra composes the config, naming the key;
- impossible combinations (negative learning rate, a validation fraction outside (0, 1), an
  unknown device) fail in :func:`validate_config` before any data is touched, naming the key.

The policy block is typed too: :class:`forcediff.model.policy_config.DiffusionPolicyConfig` is
registered as ``diffusion_policy_schema`` in the ``policy`` group and extended by
``conf/policy/diffusion_unet.yaml``, so ``policy.horizn=16`` or ``policy.horizon=abc`` fails
while Hydra composes the config, and an impossible policy setting fails in
:func:`validate_config` (the dataclass's own checks), each naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from forcediff.modalities import (
    ABLATIONS,
    DROPOUT_ABLATION,
    DROPOUT_MODALITIES,
    DROPOUT_P,
    MASKABLE,
)
from forcediff.model.policy_config import DiffusionPolicyConfig, PolicyConfigError

TASK_SOURCES = ("sim", "real")
DEVICES = ("auto", "cpu", "cuda")
LOGGING_MODES = ("disabled", "offline", "online")
LR_SCHEDULERS = ("cosine", "constant")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the key at fault."""


class MissingPathError(FileNotFoundError):
    """A file or folder the user named (a dataset, a checkpoint) does not exist; the message
    names the key or argument that gave it."""


def missing_ablation_message() -> str:
    """The message a run without ``+ablation=...`` stops with."""
    names = ", ".join(ABLATIONS)
    return (
        "no ablation chosen: `modalities` is mandatory. Pick one of the four policies with "
        f"+ablation=NAME, NAME one of: {names} (or {DROPOUT_ABLATION}: one policy trained with "
        "modality dropout) "
        "(e.g. `python train.py +ablation=wrench_tactile scale=smoke`)."
    )


@dataclass
class ModalitiesConfig:
    """Which force modalities the policy sees (true = visible; hidden ones are zero-masked)."""

    wrench: bool = MISSING
    tactile: bool = MISSING


@dataclass
class TaskConfig:
    """Where the demonstrations come from.

    ``source: sim`` collects ``n_demos`` expert demonstrations into ``dataset_path`` when it does
    not exist; ``source: real`` requires the recorded dataset to exist.
    """

    name: str = MISSING
    source: str = "sim"
    dataset_path: str = MISSING
    """zarr replay buffer; relative paths are resolved against the directory train.py was run from."""
    n_demos: int = 100
    """Successful demonstrations to collect (sim) / at most to train on (0 = all in the buffer)."""
    n_val_demos: int = 0
    """Validation demonstrations collected in addition, after the ``n_demos`` training ones (the
    next seeds); > 0 replaces ``data.val_fraction``'s held-out share of the ``n_demos``."""
    collect_workers: int = 2
    """Worker processes for first-use collection."""
    collect_max_attempts: Optional[int] = None
    """Cap on collection attempts (null = forcediff.collect's default, 5 x missing + 10)."""
    only_successful: bool = True
    """Train only on episodes whose recorded outcome is 'success' (as the paper discards failures)."""
    env: Any = None
    """Environment ``_target_`` block used for first-use collection (sim only)."""
    agent: Any = None
    """Demonstrating agent ``_target_`` block (default: the scripted expert)."""
    collect_perturbation: Any = None
    """Collect with perturbed execution (:class:`forcediff.perturbation.Perturbation`
    fields, e.g. ``{p_chunk: 0.3, sigma: 0.006}``): the demonstrations record the expert's
    commands while chunks are executed with random offsets. Null = as planned. The env that
    policies are trained for and evaluated in (``env``) is unaffected."""


@dataclass
class DataConfig:
    """Batching and the episode-level train/validation split."""

    batch_size: int = 64
    val_fraction: float = 0.1
    """Fraction of episodes held out for validation (at least one episode when > 0)."""
    split_seed: int = 0
    in_memory: bool = True
    """Load the whole buffer into RAM (fast vectorised batches) instead of streaming from disk."""
    pad_after: Optional[int] = None
    """Padded steps after each episode's end (null = n_action_steps - 1, Diffusion Policy's; at
    most horizon - n_obs_steps, which lets windows start up to an episode's last step so that
    its final actions are learned from the states where they happen;
    :class:`forcediff.data.sampler.SequenceSampler`)."""


@dataclass
class EMAConfig:
    """Exponential moving average of the weights (Diffusion Policy's EMAModel schedule)."""

    enabled: bool = True
    power: float = 0.75
    max_value: float = 0.9999
    min_value: float = 0.0
    inv_gamma: float = 1.0
    update_after_step: int = 0


@dataclass
class EvalScenesConfig:
    """Held-out scenes of the evaluation during training: ``eval_seed(first_scene ..
    first_scene + n_scenes - 1)`` (the scene indices ``eval.py`` uses), each cut after
    ``max_steps`` control steps (null = the task's 120 s); ``video`` records the first scene."""

    first_scene: int = 0
    n_scenes: int = 10
    max_steps: Optional[int] = None
    video: bool = True


@dataclass
class ModalityDropoutConfig:
    """Probability of hiding each modality, independently per training sample (0 = never, the
    default; ``+ablation=dropout`` sets 0.5 each). Validation always uses the full mask."""

    wrench: float = 0.0
    tactile: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in MASKABLE}


@dataclass
class TrainingConfig:
    """Optimiser, schedule and loop settings (Diffusion Policy's image-UNet defaults)."""

    num_epochs: int = 200
    lr: float = 1.0e-4
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])
    weight_decay: float = 1.0e-6
    lr_scheduler: str = "cosine"
    lr_warmup_steps: int = 500
    grad_clip_norm: Optional[float] = None
    fused_optimizer: bool = True
    """AdamW as one fused kernel per step (``torch.optim.AdamW(fused=True)``, CPU and CUDA): the
    same update as the per-tensor loop, one pass over parameters and states instead of ~8."""
    bf16: bool = False
    """bf16 autocast for forward/backward (CPU with AMX, or GPU); weights stay fp32."""
    compile: bool = False
    """``torch.compile`` the encoder and U-Net of the trained policy (``compile_networks``);
    the first step compiles (minutes at the paper's scale on a CPU), checkpoints are unchanged."""
    device: str = "auto"
    """auto (CUDA when present) | cpu | cuda | cuda:N."""
    num_threads: Optional[int] = None
    """CPU threads for torch (null = torch's default, one per core). On a machine shared with
    other busy processes, 1 is much faster than oversubscribing the cores."""
    max_steps_per_epoch: Optional[int] = None
    """Cap on optimiser steps per epoch (null = one full pass over the training windows)."""
    val_every: int = 1
    """Validate every N epochs (and always after the last)."""
    val_max_batches: Optional[int] = None
    checkpoint_every: int = 1
    """Write `latest` every N epochs (and always after the last)."""
    stop_after_epoch: Optional[int] = None
    """End this process (after checkpointing) once this many epochs are done, e.g. for a
    time-limited cluster job; ``resume=true`` continues the same schedule."""
    ema: EMAConfig = field(default_factory=EMAConfig)
    eval_every: Optional[int] = None
    """Closed-loop rollouts of the (EMA) policy every N epochs and after the last, in the
    task's simulator (:mod:`forcediff.workspace.train_eval`); null = off."""
    eval_scenes: EvalScenesConfig = field(default_factory=EvalScenesConfig)
    modality_dropout: "ModalityDropoutConfig" = field(default_factory=lambda: ModalityDropoutConfig())
    """Hide each visible modality of each training sample at random (``+ablation=dropout``)."""
    init_from: Optional[str] = None
    """Start a new run from these weights (a ``.pt`` checkpoint or an export folder; its EMA
    weights and normaliser) instead of the seeded initialisation: fine-tuning on a changed
    buffer, e.g. DAgger's rounds. The optimiser, schedule and step count start afresh; null = off."""


@dataclass
class LoggingConfig:
    """Weights & Biases; ``disabled`` (default) and ``offline`` need no account."""

    mode: str = "disabled"
    project: str = "forcediff"
    entity: Optional[str] = None
    group: Optional[str] = None
    name: Optional[str] = None
    tags: list[str] = field(default_factory=list)
    progress_bar: bool = True


@dataclass
class DistributedConfig:
    """torchrun / DistributedDataParallel settings (read only when WORLD_SIZE > 1)."""

    backend: str = "auto"
    """auto (nccl on CUDA, gloo on CPU) | gloo | nccl."""
    timeout_s: int = 7200
    """Collective timeout; covers ranks waiting at the barrier while rank 0 collects data."""
    find_unused_parameters: bool = False


@dataclass
class TrainConfig:
    """Top-level training configuration (``conf/config.yaml``)."""

    task: TaskConfig = field(default_factory=TaskConfig)
    policy: Any = MISSING
    """The policy's ``_target_`` block: for ``policy=diffusion_unet`` a
    :class:`~forcediff.model.policy_config.DiffusionPolicyConfig` (typed by its schema in the
    ``policy`` group; another registered policy class may bring its own block)."""
    modalities: ModalitiesConfig = field(default_factory=ModalitiesConfig)
    scale_name: str = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    seed: int = 0
    resume: bool = False
    """Continue from ``<run_dir>/checkpoints/latest.pt`` exactly where it stopped."""
    run_dir: Optional[str] = None
    """Output directory (null = Hydra's run directory); set it with resume=true."""


POLICY_SCHEMA = "diffusion_policy_schema"
"""The ``policy`` group's schema entry (``conf/policy/diffusion_unet.yaml`` extends it)."""


def register_configs() -> None:
    """Register the schema, the policy group's schema (:data:`POLICY_SCHEMA`) and the ``ablation``
    group (``+ablation=NAME``, one entry per :data:`forcediff.modalities.ABLATIONS` mask,
    setting the top-level ``modalities``, and
    ``+ablation=dropout``: both modalities visible, ``policy.mask_input=true`` and
    ``training.modality_dropout`` = :data:`forcediff.modalities.DROPOUT_P`) in Hydra's
    ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(group="policy", name=POLICY_SCHEMA, node=DiffusionPolicyConfig)
    for name, mask in ABLATIONS.items():
        cs.store(group="ablation", name=name, node={"modalities": dict(mask)}, package="_global_")
    cs.store(group="ablation", name=DROPOUT_ABLATION, package="_global_", node={
        "modalities": dict(DROPOUT_MODALITIES),
        "policy": {"mask_input": True},        # the network sees the applied mask
        "training": {"modality_dropout": dict(DROPOUT_P)},
    })


register_configs()


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"config key `{key}`: {msg}")


def check_targets(node: Any, key: str = "policy") -> None:
    """Refuse a block that a checkpoint could not rebuild: every ``_target_`` (recursively) must
    be registered (:mod:`forcediff.stored.targets`) and no Hydra special key (``_partial_``,
    ``_args_``, ...) may appear; the error names the key. Interpolations are resolved first."""
    from forcediff.stored.targets import TargetError, check_stored

    if isinstance(node, DictConfig) or OmegaConf.is_list(node):
        node = OmegaConf.to_container(node, resolve=True)
    try:
        check_stored(node, key)
    except TargetError as e:
        raise ConfigError(f"config key `{e.key}`: {e.reason}") from None


def validate_config(cfg: DictConfig) -> TrainConfig:
    """Check a composed config and return it as a :class:`TrainConfig` object.

    Raises:
        SystemExit: ``modalities`` is missing (no ``+ablation=``), naming the four choices.
        ConfigError: an impossible value, naming the key.
    """
    if OmegaConf.is_missing(cfg, "modalities") or any(
        OmegaConf.is_missing(cfg.modalities, k) for k in MASKABLE
    ):
        raise SystemExit(missing_ablation_message())
    missing = sorted(OmegaConf.missing_keys(cfg))
    _check(not missing, missing[0] if missing else "", "is mandatory (???) but was not set")
    check_targets(cfg.policy, "policy")  # the policy is rebuilt from checkpoints: registered targets only
    try:
        c: TrainConfig = OmegaConf.to_object(cfg)  # type: ignore[assignment]
    except PolicyConfigError as e:   # DiffusionPolicyConfig's own checks of the policy block
        raise ConfigError(f"config key {e}") from None
    t, tr, d = c.task, c.training, c.data
    _check(t.source in TASK_SOURCES, "task.source", f"{t.source!r} not in {TASK_SOURCES}")
    _check(t.n_demos >= 0, "task.n_demos", f"must be >= 0, got {t.n_demos}")
    _check(t.n_val_demos >= 0, "task.n_val_demos", f"must be >= 0, got {t.n_val_demos}")
    _check(t.n_val_demos == 0 or t.n_demos > 0, "task.n_val_demos",
           "needs task.n_demos > 0 (the validation demos follow the n_demos training ones)")
    _check(t.collect_max_attempts is None or t.collect_max_attempts >= 1, "task.collect_max_attempts",
           f"must be null or >= 1, got {t.collect_max_attempts}")
    _check(t.collect_workers >= 1, "task.collect_workers", f"must be >= 1, got {t.collect_workers}")
    _check(bool(t.dataset_path), "task.dataset_path", "must be a path")
    _check(d.batch_size >= 1, "data.batch_size", f"must be >= 1, got {d.batch_size}")
    _check(0.0 <= d.val_fraction < 1.0, "data.val_fraction", f"must be in [0, 1), got {d.val_fraction}")
    _check(tr.num_epochs >= 1, "training.num_epochs", f"must be >= 1, got {tr.num_epochs}")
    _check(tr.lr > 0, "training.lr", f"must be > 0, got {tr.lr}")
    _check(len(tr.betas) == 2 and all(0.0 <= b < 1.0 for b in tr.betas), "training.betas",
           f"must be two values in [0, 1), got {tr.betas}")
    _check(tr.weight_decay >= 0, "training.weight_decay", f"must be >= 0, got {tr.weight_decay}")
    _check(tr.lr_scheduler in LR_SCHEDULERS, "training.lr_scheduler",
           f"{tr.lr_scheduler!r} not in {LR_SCHEDULERS}")
    _check(tr.lr_warmup_steps >= 0, "training.lr_warmup_steps", f"must be >= 0, got {tr.lr_warmup_steps}")
    _check(tr.grad_clip_norm is None or tr.grad_clip_norm > 0, "training.grad_clip_norm",
           f"must be null or > 0, got {tr.grad_clip_norm}")
    _check(tr.device in DEVICES or tr.device.startswith("cuda:"), "training.device",
           f"{tr.device!r} not in {DEVICES} or cuda:N")
    _check(tr.max_steps_per_epoch is None or tr.max_steps_per_epoch >= 1, "training.max_steps_per_epoch",
           f"must be null or >= 1, got {tr.max_steps_per_epoch}")
    _check(tr.val_every >= 1, "training.val_every", f"must be >= 1, got {tr.val_every}")
    _check(tr.checkpoint_every >= 1, "training.checkpoint_every", f"must be >= 1, got {tr.checkpoint_every}")
    _check(tr.num_threads is None or tr.num_threads >= 1, "training.num_threads",
           f"must be null or >= 1, got {tr.num_threads}")
    _check(tr.stop_after_epoch is None or tr.stop_after_epoch >= 1, "training.stop_after_epoch",
           f"must be null or >= 1, got {tr.stop_after_epoch}")
    _check(tr.eval_every is None or tr.eval_every >= 1, "training.eval_every",
           f"must be null or >= 1, got {tr.eval_every}")
    if tr.eval_every is not None:
        _check(t.source == "sim" or t.env is not None, "training.eval_every",
               f"task {t.name} is recorded on the robot (task.source={t.source}) and has no simulator "
               "(task.env) to evaluate in; set training.eval_every=null")
    es = tr.eval_scenes
    _check(es.first_scene >= 0, "training.eval_scenes.first_scene", f"must be >= 0, got {es.first_scene}")
    _check(es.n_scenes >= 1, "training.eval_scenes.n_scenes", f"must be >= 1, got {es.n_scenes}")
    _check(es.max_steps is None or es.max_steps >= 1, "training.eval_scenes.max_steps",
           f"must be null or >= 1, got {es.max_steps}")
    for k, p in tr.modality_dropout.as_dict().items():
        _check(0.0 <= p <= 1.0, f"training.modality_dropout.{k}", f"must be a probability in [0, 1], got {p}")
        _check(p == 0 or getattr(c.modalities, k), f"training.modality_dropout.{k}",
               f"is {p} but this policy never sees {k} (modalities.{k}=false)")
    e = tr.ema
    _check(0.0 <= e.min_value <= e.max_value <= 1.0, "training.ema.max_value",
           f"need 0 <= min_value <= max_value <= 1, got {e.min_value}, {e.max_value}")
    _check(e.power > 0, "training.ema.power", f"must be > 0, got {e.power}")
    _check(c.logging.mode in LOGGING_MODES, "logging.mode", f"{c.logging.mode!r} not in {LOGGING_MODES}")
    _check(c.distributed.backend in ("auto", "gloo", "nccl"), "distributed.backend",
           f"{c.distributed.backend!r} not in ('auto', 'gloo', 'nccl')")
    return c
