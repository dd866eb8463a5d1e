"""``forcediff-eval`` / ``python eval.py``: evaluate trained policies on unseen scenes."""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from forcediff.cli import CONF_DIR, existing_path, exit_on_user_error


def summary_line(name: str, s: dict) -> str:
    """One policy's summary (``summary.json`` fields) as the line eval prints."""
    t = "–" if s["success_time_mean"] != s["success_time_mean"] else \
        f"{s['success_time_mean']:.1f} ± {s['success_time_sem']:.1f} s"
    return (f"{name}: {s['success']}/{s['n']} success, {s['timeout']} timeout, {s['excessive_force']} "
            f"excessive force, {s.get('fault', 0)} sensor fault; success time {t}; "
            f"{s['failed_reactions']} failed reactions")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="eval")
@exit_on_user_error
def _main(cfg: DictConfig) -> None:
    from forcediff.workspace.evaluate import (
        EvaluationError,
        checkpoint_info,
        checkpoint_jobs,
        eval_modalities,
        evaluate,
        evaluation_env,
    )

    paths = list(cfg.checkpoints or []) + ([cfg.checkpoint] if cfg.checkpoint else [])
    if not paths:
        raise EvaluationError("no checkpoint: give checkpoint=PATH or 'checkpoints=[A,B]'")
    for p in paths:
        existing_path(p, "checkpoint")
    infos = [checkpoint_info(p) for p in paths]   # each file read and verified once here
    jobs = checkpoint_jobs(paths, cfg.out, names=list(cfg.names) if cfg.names else None, device=cfg.device,
                           seed=cfg.seed, num_inference_steps=cfg.num_inference_steps,
                           inference_dtype=cfg.inference_dtype, compile=cfg.compile, infos=infos,
                           n_action_steps=cfg.n_action_steps,
                           modalities=eval_modalities(
                               cfg.mask, OmegaConf.to_container(cfg.modalities) if cfg.modalities else None))
    user_env = OmegaConf.to_container(cfg.env, resolve=True) if cfg.env is not None else None
    env = evaluation_env(user_env, infos)
    summaries = evaluate(jobs, cfg.n_scenes, cfg.out, env=env, workers=cfg.workers,
                         envs_per_worker=cfg.envs_per_worker, max_steps=cfg.max_steps,
                         n_videos=cfg.n_videos, latency_steps=cfg.latency_steps, resume=cfg.resume,
                         progress=cfg.progress, first_scene=cfg.first_scene,
                         guard=OmegaConf.to_container(cfg.guard, resolve=True),
                         execution=OmegaConf.to_container(cfg.execution, resolve=True))
    log = logging.getLogger("forcediff.eval")
    for name, s in summaries.items():
        log.info(summary_line(name, s))
    log.info(f"table: {cfg.out}/table.md")


def main() -> None:
    """Entry point of ``forcediff-eval`` and ``python eval.py``. The worker server starts first:
    it imports what evaluation workers need while this process composes the config, imports
    torch and reads the checkpoints, so the workers start forked and ready."""
    from forcediff.cli.hydra_errors import run_hydra_main
    from forcediff.cli.train import program
    from forcediff.workers import start_worker_server

    start_worker_server()
    run_hydra_main(_main, "eval", program("eval"), output_keys=("out", "hydra.run.dir"))
