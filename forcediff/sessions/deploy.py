"""A trained policy on the arm (or the simulator) at 10 Hz, inference overlapped with execution
(:class:`~forcediff.hardware.async_agent.AsyncChunkAgent`)."""

from __future__ import annotations

from forcediff.sessions.config import DeployConfig, PolicyRunConfig, build_env
from forcediff.sessions.operator import SessionEnv, make_view, scene_prompt_factory
from forcediff.task import eval_seed


def make_policy_agent(checkpoint: str, cfg: PolicyRunConfig):
    """The checkpoint's agent with ``cfg``'s device, seed and inference overrides, overlapped
    with execution (:class:`AsyncChunkAgent`, joining chunks by ``cfg.execution``) when
    ``cfg.overlap``; without overlap the rollout loop joins them (:func:`rollout_options`)."""
    from forcediff.workspace.evaluate import policy_agent

    agent = policy_agent(checkpoint, device=cfg.device, seed=cfg.seed,
                         num_inference_steps=cfg.num_inference_steps,
                         inference_dtype=cfg.inference_dtype, compile=cfg.compile)
    if cfg.overlap:
        from forcediff.hardware.async_agent import AsyncChunkAgent

        return AsyncChunkAgent(agent, lead_steps=cfg.lead_steps, execution=cfg.execution)
    return agent


def rollout_options(cfg: PolicyRunConfig) -> dict:
    """``run_episode`` keywords of a session: the gentleness guard, and the chunk hand-off
    when the rollout loop (not the async agent) joins the chunks."""
    return {"guard": cfg.guard, "execution": None if cfg.overlap else cfg.execution}


def run_deploy(cfg: DeployConfig) -> list[dict]:
    """Run the policy ``cfg.n_episodes`` times on scene ``eval_seed(cfg.scene)``."""
    from forcediff.rollout import run_episode

    agent = make_policy_agent(cfg.checkpoint, cfg)
    view, window = make_view(cfg.view)
    hw = None
    results = []
    try:
        confirm = None
        if cfg.robot == "flexiv":
            from forcediff.hardware.robot_env import terminal_confirm

            confirm = terminal_confirm
        env, hw = build_env(cfg.robot, cfg, confirm=confirm,
                             scene_prompt=scene_prompt_factory(None) if cfg.robot == "flexiv" else None)
        senv = SessionEnv(env, None, view, realtime=cfg.robot == "sim" and cfg.sim.realtime)
        for k in range(cfg.n_episodes):
            seed = eval_seed(cfg.scene)
            res = run_episode(senv, agent, seed=seed, record=False, max_steps=cfg.max_steps,
                              **rollout_options(cfg))
            row = {"episode": k, "seed": seed, "outcome": res.outcome.value, "success_time": res.success_time,
                   "n_steps": res.n_steps, "limit": res.limit,
                   "stalls": getattr(agent, "stalls", None), "skipped": getattr(agent, "skipped", None),
                   **{k: res.execution[k] for k in ("guard_active_steps", "guard_reverse_steps")
                      if k in res.execution}}
            results.append(row)
            print(row, flush=True)
            if cfg.out:
                from forcediff.analysis.records import EpisodeRecord, write_record

                meta = {"checkpoint": cfg.checkpoint, "robot": cfg.robot}
                rec = EpisodeRecord.from_result(res, "deploy", cfg.scene * 1000 + k, meta=meta)
                write_record(cfg.out, rec)
        return results
    finally:
        if hasattr(agent, "close"):
            agent.close()
        if hw is not None:
            hw.close()
        if window is not None:
            window.close()
