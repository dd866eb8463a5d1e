"""The process layout of a training job: one process, or one rank of a ``torchrun`` launch
(``torch.distributed`` with gloo on CPU, NCCL on CUDA)."""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch

from forcediff.workers import resolve_device
from forcediff.workspace.config import TrainConfig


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
