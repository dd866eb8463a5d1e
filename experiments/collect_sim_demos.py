"""Collect simulated demonstrations into a replay buffer.

    python experiments/collect_sim_demos.py n_demos=100 out=data/sim_demos.zarr
    python experiments/collect_sim_demos.py n_demos=10 workers=1 agent=expert

Resumable: re-running tops the buffer up to ``n_demos`` (seeds already recorded or
discarded are skipped). Ctrl-C leaves a consistent buffer.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from forcediff.collect import CollectionError, collect_demos, default_dataset_path


@hydra.main(version_base="1.3", config_path="../conf", config_name="collect")
def main(cfg: DictConfig) -> None:
    out = Path(to_absolute_path(cfg.out if cfg.out else str(default_dataset_path(cfg.task, cfg.n_demos))))
    env = OmegaConf.to_container(cfg.env, resolve=True)
    agent = OmegaConf.to_container(cfg.agent, resolve=True)
    try:
        report = collect_demos(out, cfg.n_demos, env=env, agent=agent, workers=cfg.workers,
                               max_attempts=cfg.max_attempts, progress=cfg.progress, keep=cfg.keep)
    except CollectionError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(f"interrupted: {out} keeps every completed demonstration", file=sys.stderr)
        sys.exit(130)
    print(report.summary())


if __name__ == "__main__":
    main()
