"""What the hardware CLIs do, as functions (the CLIs in ``experiments/`` only parse config):

* :func:`run_teleop` — a person drives the simulator or the arm (SpaceMouse or keyboard)
  through the shared rollout loop; demonstrations go into the same zarr replay buffer as the
  simulator's; an episode that exceeds a force limit is ended (by the env's impulse
  monitor) and discarded, as in the paper.
* :func:`run_deploy` — a trained policy on the arm (or the simulator) at 10 Hz, inference
  overlapped with execution (:class:`~forcediff.hardware.async_agent.AsyncChunkAgent`).
* :func:`run_real_eval` — the paper's real evaluation: for each evaluation seed the scene
  schematic is shown for the operator to populate the shelf, every policy runs on that same
  scene, outcomes are confirmed by the operator where they cannot be sensed, and records go
  into the same format as ``eval.py`` writes (so the same analysis and notebook apply).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from forcediff.hardware.config import (
    DeployConfig,
    PolicyRunConfig,
    RealEvalConfig,
    TeleopConfig,
    build_flexiv_env,
    build_sim_env,
)
from forcediff.safety import Outcome
from forcediff.schema import CONTROL_DT
from forcediff.task import eval_seed, train_seed


class SessionEnv:
    """Wraps an env for a person in the loop: 10 Hz pacing (simulator), operator view, and
    ending the episode when the teleoperator asks ('done' / 'discard')."""

    def __init__(self, env, agent=None, view=None, realtime: bool = False):
        self.env, self.agent, self.view, self.realtime = env, agent, view, realtime
        self.unwrapped = getattr(env, "unwrapped", env)
        self.discarded = False
        self._t_next = 0.0

    def _show(self, obs, info):
        if self.view is not None:
            st = info.get("impulse")
            text = f"t={info.get('sim_time', 0):.1f}s {info.get('outcome', '')}"
            if st is not None and st.warning:
                text += " FORCE WARNING"
            self.view.update(obs, text)

    def reset(self, seed=None, options=None):
        self.discarded = False
        if self.agent is not None and hasattr(self.agent, "end_reason"):
            self.agent.end_reason = None
        obs, info = self.env.reset(seed=seed)
        if self.view is not None:
            self.view.reset()
        self._show(obs, info)
        self._t_next = time.monotonic() + CONTROL_DT
        return obs, info

    def step(self, action):
        end = getattr(self.agent, "end_reason", None)
        if end == "done" and hasattr(self.env, "request_end"):
            self.env.request_end(Outcome.SUCCESS.value)  # the operator says the task is done
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.realtime:
            delay = self._t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._t_next = max(self._t_next + CONTROL_DT, time.monotonic())
        if end is not None and not (terminated or truncated):
            truncated = True
        if end == "discard":
            self.discarded = True
        self._show(obs, info)
        return obs, reward, terminated, truncated, info

    def close(self):
        self.env.close()


def _make_view(enabled: bool):
    if not enabled:
        return None, None
    from forcediff.hardware.operator_view import OperatorView, OperatorWindow

    window = OperatorWindow()
    return OperatorView(window=window), window


def scene_text(seed: int) -> str:
    """The scene as a text grid for the operator: opening at the bottom, column 0 on the left."""
    from forcediff.sim.scene import GRID_COLS, GRID_ROWS, sample_scene

    scene = sample_scene(seed)
    cells = {p.cell: p.kind for p in scene.objects}
    lines = [f"scene seed {seed}: back wall"]
    for r in reversed(range(GRID_ROWS)):
        lines.append(" ".join(f"{cells.get((c, r), '.'):>14}" for c in range(GRID_COLS)))
    lines.append("(opening; left wall = first column)")
    return "\n".join(lines)


def _input(prompt: str) -> str:
    import builtins

    return builtins.input(prompt)


def scene_prompt_factory(out_dir: Path | None, wait: Callable[[str], Any] | str | None = "input"):
    """``prompt(seed)``: print the scene, save its schematic, wait for the operator
    (``wait="input"``: the terminal's Enter key, looked up when prompting)."""
    def prompt(seed):
        if seed is None:
            return
        text = scene_text(seed)
        if out_dir is not None:
            from forcediff.sim.scene import render_schematic

            out_dir.mkdir(parents=True, exist_ok=True)
            path = out_dir / f"scene_{seed}.png"
            if not path.exists():
                render_schematic(seed, path)
            text += f"\nschematic: {path}"
        print(text, flush=True)
        if wait is not None:
            fn = _input if wait == "input" else wait
            fn("populate the shelf as shown, clear the arm's path, then press Enter ")
    return prompt


def window_confirm(question: str) -> bool:
    """Ask the operator in the pygame window: press Y (yes) or N (no)."""
    import pygame

    print(f"{question} [press Y or N in the operator window]", flush=True)
    pygame.display.set_caption(f"{question} [Y/N]")
    while True:
        ev = pygame.event.wait()
        if ev.type == pygame.KEYDOWN and ev.key in (pygame.K_y, pygame.K_n):
            pygame.display.set_caption("forcediff operator view")
            return ev.key == pygame.K_y


def _build_env(robot: str, cfg, confirm=None, scene_prompt=None):
    if robot == "sim":
        return build_sim_env(cfg.sim), None
    return build_flexiv_env(cfg.flexiv, confirm=confirm, scene_prompt=scene_prompt)


# --------------------------------------------------------------------------------------
# Teleoperation
# --------------------------------------------------------------------------------------
def _teleop_device(cfg: TeleopConfig):
    if cfg.input == "keyboard":
        from forcediff.hardware.keyboard import KeyboardInput

        return KeyboardInput()
    from forcediff.hardware.spacemouse import SpaceMouseInput, open_spacemouse

    return SpaceMouseInput(open_spacemouse(cfg.spacemouse_device))


def run_teleop(cfg: TeleopConfig, device=None, confirm=None) -> dict:
    """Record ``cfg.n_demos`` kept demonstrations into ``cfg.out``; returns a report dict."""
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.hardware.teleop import TeleopAgent, TeleopLimits
    from forcediff.rollout import run_episode

    out = Path(cfg.out)
    buffer = ReplayBuffer.open(out, mode="a") if out.exists() else ReplayBuffer.create(out)
    view, window = _make_view(cfg.view or cfg.input == "keyboard")
    hw = None
    try:
        device = device if device is not None else _teleop_device(cfg)
        agent = TeleopAgent(device, TeleopLimits(max_speed=cfg.max_speed, max_yaw_rate=cfg.max_yaw_rate))
        if cfg.robot == "flexiv" and confirm is None:
            from forcediff.hardware.robot_env import terminal_confirm

            confirm = terminal_confirm
        env, hw = _build_env(cfg.robot, cfg, confirm=confirm,
                             scene_prompt=scene_prompt_factory(out.parent / "scenes")
                             if cfg.robot == "flexiv" else None)
        senv = SessionEnv(env, agent, view, realtime=cfg.robot == "sim" and cfg.sim.realtime)
        kept, attempts, outcomes = 0, 0, []
        max_attempts = cfg.max_attempts or 3 * cfg.n_demos
        seed_index = cfg.first_scene
        while kept < cfg.n_demos and attempts < max_attempts:
            seed = train_seed(seed_index)
            attempts += 1

            def keep(res) -> bool:
                if senv.discarded or res.outcome in (Outcome.EXCESSIVE_FORCE, Outcome.FAULT):
                    return False
                return res.outcome == Outcome.SUCCESS or cfg.keep == "no_excessive_force"

            res = run_episode(senv, agent, seed=seed, buffer=buffer, record_if=keep,
                              max_steps=cfg.max_steps, meta={"teleop_input": cfg.input})
            kept_this = keep(res) and res.n_steps > 0
            outcomes.append({"seed": seed, "outcome": res.outcome.value, "n_steps": res.n_steps,
                             "kept": kept_this, "discarded_by_operator": senv.discarded})
            print(f"demo attempt {attempts}: seed {seed} {res.outcome.value} ({res.n_steps} steps) "
                  f"{'kept' if kept_this else 'discarded'}", flush=True)
            if kept_this:
                kept += 1
                seed_index += 1
            if window is not None and window.closed:
                break
        return {"out": str(out), "kept": kept, "attempts": attempts, "episodes": outcomes,
                "n_episodes_in_buffer": buffer.n_episodes}
    finally:
        if hw is not None:
            hw.close()
        if window is not None:
            window.close()


# --------------------------------------------------------------------------------------
# Policies on the robot
# --------------------------------------------------------------------------------------
def make_policy_agent(checkpoint: str, cfg: PolicyRunConfig):
    """The checkpoint's agent with ``cfg``'s device, seed and inference overrides, overlapped
    with execution (:class:`AsyncChunkAgent`) when ``cfg.overlap``."""
    from forcediff.workspace.evaluate import policy_agent

    agent = policy_agent(checkpoint, device=cfg.device, seed=cfg.seed,
                         num_inference_steps=cfg.num_inference_steps,
                         inference_dtype=cfg.inference_dtype, compile=cfg.compile)
    if cfg.overlap:
        from forcediff.hardware.async_agent import AsyncChunkAgent

        return AsyncChunkAgent(agent, lead_steps=cfg.lead_steps)
    return agent


def run_deploy(cfg: DeployConfig) -> list[dict]:
    """Run the policy ``cfg.n_episodes`` times on scene ``eval_seed(cfg.scene)``."""
    from forcediff.rollout import run_episode

    agent = make_policy_agent(cfg.checkpoint, cfg)
    view, window = _make_view(cfg.view)
    hw = None
    results = []
    try:
        confirm = None
        if cfg.robot == "flexiv":
            from forcediff.hardware.robot_env import terminal_confirm

            confirm = terminal_confirm
        env, hw = _build_env(cfg.robot, cfg, confirm=confirm,
                             scene_prompt=scene_prompt_factory(None) if cfg.robot == "flexiv" else None)
        senv = SessionEnv(env, None, view, realtime=cfg.robot == "sim" and cfg.sim.realtime)
        for k in range(cfg.n_episodes):
            seed = eval_seed(cfg.scene)
            res = run_episode(senv, agent, seed=seed, record=False, max_steps=cfg.max_steps)
            row = {"episode": k, "seed": seed, "outcome": res.outcome.value, "success_time": res.success_time,
                   "n_steps": res.n_steps, "limit": res.limit,
                   "stalls": getattr(agent, "stalls", None), "skipped": getattr(agent, "skipped", None)}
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


def run_real_eval(cfg: RealEvalConfig, confirm: Callable[[str], bool] | None = None,
                  scene_wait: Callable[[str], Any] | str | None = "input") -> dict:
    """Every policy on every scene, scene by scene; records + summaries like ``eval.py``."""
    from forcediff.analysis.records import EpisodeRecord, write_record
    from forcediff.rollout import run_episode
    from forcediff.workspace.evaluate import (
        _done,
        checkpoint_jobs,
        prepare_output,
        run_identity,
        write_outputs,
    )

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
    view, window = _make_view(cfg.view)
    prompt = scene_prompt_factory(out / "scenes", wait=scene_wait)
    env, hw = _build_env(cfg.robot, cfg, confirm=confirm)
    senv = SessionEnv(env, None, view, realtime=False)
    try:
        for i in range(cfg.first_scene, cfg.first_scene + cfg.n_scenes):
            seed = eval_seed(i)
            todo = [j for j in jobs if not (cfg.resume and _done(j, i, cfg.max_steps))]
            if not todo:
                continue
            for job in todo:
                if cfg.robot == "flexiv":
                    print(f"policy {job.name} on scene {i}:", flush=True)
                    prompt(seed)  # re-populate the same scene before every policy
                res = run_episode(senv, agents[job.name], seed=seed, record=False, max_steps=cfg.max_steps)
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
