"""``forcediff-collect`` / ``python experiments/collect_sim_demos.py``: collect simulated
demonstrations with the scripted expert into a replay buffer (resumable)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from forcediff.cli import CONF_DIR, exit_on_user_error


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="collect")
@exit_on_user_error
def _main(cfg: DictConfig) -> None:
    from hydra.utils import to_absolute_path

    from forcediff.collect import collect_demos, default_dataset_path

    out = Path(to_absolute_path(cfg.out if cfg.out else str(default_dataset_path(cfg.task, cfg.n_demos))))
    env = OmegaConf.to_container(cfg.env, resolve=True)
    agent = OmegaConf.to_container(cfg.agent, resolve=True)
    try:
        report = collect_demos(out, cfg.n_demos, env=env, agent=agent, workers=cfg.workers,
                               max_attempts=cfg.max_attempts, progress=cfg.progress, keep=cfg.keep,
                               perturbation=OmegaConf.to_container(cfg.perturbation, resolve=True)
                               if cfg.perturbation is not None else None)
    except KeyboardInterrupt:
        print(f"interrupted: {out} keeps every completed demonstration", file=sys.stderr)
        sys.exit(130)
    logging.getLogger("forcediff.collect").info(report.summary())


def main() -> None:
    """Entry point of ``forcediff-collect`` and ``python experiments/collect_sim_demos.py``."""
    from forcediff.cli.hydra_errors import run_hydra_main

    run_hydra_main(_main, "collect", "forcediff-collect", output_keys=("out",))
