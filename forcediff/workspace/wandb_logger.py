"""Weights & Biases logging of a training run (rank 0 only)."""

from __future__ import annotations

import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from forcediff.workspace.config import TrainConfig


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
