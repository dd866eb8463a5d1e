"""A person in the loop: the session env (10 Hz pacing, the operator view, ending an episode
when the operator asks), the operator window, the scene schematic an operator populates the
shelf from, and confirmation in the window."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from forcediff.safety import Outcome
from forcediff.schema import CONTROL_DT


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


def make_view(enabled: bool):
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
