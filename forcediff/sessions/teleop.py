"""Teleoperation: a person drives the simulator or the arm (SpaceMouse or keyboard) through the
shared rollout loop; demonstrations go into the same zarr replay buffer as the simulator's; an
episode that exceeds a force limit is ended (by the env's impulse monitor) and discarded, as in
the paper."""

from __future__ import annotations

from pathlib import Path

from forcediff.safety import Outcome
from forcediff.sessions.config import TeleopConfig, build_env
from forcediff.sessions.operator import SessionEnv, make_view, scene_prompt_factory
from forcediff.task import train_seed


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
    view, window = make_view(cfg.view or cfg.input == "keyboard")
    hw = None
    try:
        device = device if device is not None else _teleop_device(cfg)
        agent = TeleopAgent(device, TeleopLimits(max_speed=cfg.max_speed, max_yaw_rate=cfg.max_yaw_rate))
        if cfg.robot == "flexiv" and confirm is None:
            from forcediff.hardware.robot_env import terminal_confirm

            confirm = terminal_confirm
        env, hw = build_env(cfg.robot, cfg, confirm=confirm,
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
