"""Evaluate trained policies on unseen scenes: ``python eval.py checkpoint=PATH n_scenes=40 out=DIR``.

PATH is a ``.pt`` training checkpoint or an exported policy folder (``config.json`` +
``model.safetensors``, written by ``forcediff.save_policy`` or as ``checkpoints/best/``).

Several at once (same scenes, one summary each, a combined table)::

    python eval.py 'checkpoints=[runs/a/checkpoints/latest.pt,runs/b/checkpoints/latest.pt]' out=DIR

Writes DIR/summary.json (n, success, timeout, excessive_force, fault, success_time_mean,
success_time_sem, failed_reactions, ...), per-episode records in DIR/episodes/, videos of the
first episodes, the outcome table (table.md / table.csv) and force–motion heatmaps. Settings:
conf/eval.yaml; the driver is forcediff/workspace/evaluate.py.
"""

import hydra
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    from forcediff.workspace.evaluate import (
        EvaluationError,
        checkpoint_info,
        checkpoint_jobs,
        evaluate,
        evaluation_env,
    )

    paths = list(cfg.checkpoints or []) + ([cfg.checkpoint] if cfg.checkpoint else [])
    if not paths:
        raise EvaluationError("no checkpoint: give checkpoint=PATH or 'checkpoints=[A,B]'")
    infos = [checkpoint_info(p) for p in paths]   # each file read and verified once here
    jobs = checkpoint_jobs(paths, cfg.out, names=list(cfg.names) if cfg.names else None, device=cfg.device,
                           seed=cfg.seed, num_inference_steps=cfg.num_inference_steps,
                           inference_dtype=cfg.inference_dtype, compile=cfg.compile, infos=infos,
                           n_action_steps=cfg.n_action_steps,
                           modalities=OmegaConf.to_container(cfg.modalities) if cfg.modalities else None)
    user_env = OmegaConf.to_container(cfg.env, resolve=True) if cfg.env is not None else None
    env = evaluation_env(user_env, infos)
    summaries = evaluate(jobs, cfg.n_scenes, cfg.out, env=env, workers=cfg.workers,
                         envs_per_worker=cfg.envs_per_worker, max_steps=cfg.max_steps,
                         n_videos=cfg.n_videos, latency_steps=cfg.latency_steps, resume=cfg.resume,
                         progress=cfg.progress, first_scene=cfg.first_scene)
    for name, s in summaries.items():
        t = "–" if s["success_time_mean"] != s["success_time_mean"] else \
            f"{s['success_time_mean']:.1f} ± {s['success_time_sem']:.1f} s"
        print(f"{name}: {s['success']}/{s['n']} success, {s['timeout']} timeout, {s['excessive_force']} "
              f"excessive force, {s.get('fault', 0)} sensor fault; success time {t}; "
              f"{s['failed_reactions']} failed reactions")
    print(f"table: {cfg.out}/table.md")


if __name__ == "__main__":
    main()
