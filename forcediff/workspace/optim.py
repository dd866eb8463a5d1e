"""The training recipe's optimiser and learning-rate schedule: AdamW (optionally fused) and a
cosine schedule with linear warm-up (or a constant rate after the warm-up)."""

from __future__ import annotations

import math

import torch

from forcediff.workspace.config import TrainConfig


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
