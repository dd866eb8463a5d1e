"""The paper's real evaluation: for each evaluation seed the scene schematic is shown for the
operator to populate the shelf, every policy runs on that same scene, outcomes are confirmed by
the operator where they cannot be sensed, and records go into the format ``eval.py`` writes
(so the same analysis and notebook apply)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from forcediff.sessions.config import RealEvalConfig, build_env
from forcediff.sessions.deploy import make_policy_agent, rollout_options
from forcediff.sessions.operator import SessionEnv, make_view, scene_prompt_factory, window_confirm
from forcediff.task import eval_seed


def run_real_eval(cfg: RealEvalConfig, confirm: Callable[[str], bool] | None = None,
                  scene_wait: Callable[[str], Any] | str | None = "input") -> dict:
    """Every policy on every scene, scene by scene; records + summaries like ``eval.py``."""
    from forcediff.analysis.records import EpisodeRecord, write_record
    from forcediff.rollout import run_episode
    from forcediff.workspace.eval_resume import episode_recorded, prepare_output, run_identity
    from forcediff.workspace.evaluate import checkpoint_jobs, write_outputs

    if not cfg.checkpoints:
        raise ValueError("real_eval needs checkpoints=[PATH, ...]")
    out = Path(cfg.out)
    jobs = checkpoint_jobs(list(cfg.checkpoints), out, device=cfg.device, seed=cfg.seed,
                           num_inference_steps=cfg.num_inference_steps, inference_dtype=cfg.inference_dtype,
                           compile=cfg.compile)
    for job in jobs:   # resume refuses a folder of another checkpoint or other settings
        prepare_output(job, run_identity(job, cfg.robot, cfg.max_steps, 0), cfg.resume)
    if confirm is None:
        if cfg.confirm == "auto_yes":
            def confirm(q):
                return True
        elif cfg.confirm == "window":
            if not cfg.view:
                raise ValueError("confirm=window needs view=true (the operator window)")
            confirm = window_confirm
        else:
            from forcediff.hardware.robot_env import terminal_confirm

            confirm = terminal_confirm
    agents = {j.name: make_policy_agent(j.agent["checkpoint"], cfg) for j in jobs}
    view, window = make_view(cfg.view)
    prompt = scene_prompt_factory(out / "scenes", wait=scene_wait)
    env, hw = build_env(cfg.robot, cfg, confirm=confirm)
    senv = SessionEnv(env, None, view, realtime=False)
    try:
        for i in range(cfg.first_scene, cfg.first_scene + cfg.n_scenes):
            seed = eval_seed(i)
            todo = [j for j in jobs if not (cfg.resume and episode_recorded(j, i, cfg.max_steps))]
            if not todo:
                continue
            for job in todo:
                if cfg.robot == "flexiv":
                    print(f"policy {job.name} on scene {i}:", flush=True)
                    prompt(seed)  # re-populate the same scene before every policy
                res = run_episode(senv, agents[job.name], seed=seed, record=False, max_steps=cfg.max_steps,
                                  **rollout_options(cfg))
                rec = EpisodeRecord.from_result(res, job.name, i, meta={
                    **job.meta, "max_steps": cfg.max_steps, "latency_steps": 0, "source": cfg.robot,
                    "stalls": getattr(agents[job.name], "stalls", None)})
                write_record(job.out, rec)
                print(f"scene {i} {job.name}: {rec.outcome} ({rec.n_steps} steps)", flush=True)
        scenes = range(cfg.first_scene, cfg.first_scene + cfg.n_scenes)
        return write_outputs(jobs, out, scenes, max_steps=cfg.max_steps)
    finally:
        for a in agents.values():
            if hasattr(a, "close"):
                a.close()
        if hw is not None:
            hw.close()
        if window is not None:
            window.close()
