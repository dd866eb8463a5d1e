"""What one training job holds while it runs (:class:`TrainingRun`) and where its outputs go
(the run directory's file names)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from forcediff.workspace.config import TrainConfig
from forcediff.workspace.distributed import Dist

CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.pt"
BEST = "best.pt"
BEST_EXPORT = "best"
"""The lowest-validation-loss policy (EMA weights), pickle-free: ``checkpoints/best/``
(config.json + model.safetensors, :func:`forcediff.save_policy`)."""
SUMMARY = "summary.json"
RESOLVED_CONFIG = "config.yaml"


@dataclass
class TrainingRun:
    """Everything one training job holds while it runs (built by :func:`forcediff.workspace.train._setup`)."""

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
