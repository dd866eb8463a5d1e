"""Keyboard teleoperation (pygame key events), so a person can drive the simulator or the arm
without a SpaceMouse. Needs a pygame window with focus (the operator view provides it).

Keys (held = move at full speed): W/S into / out of the cabinet (±x), A/D left / right (±y),
R/F up / down (±z), Q/E yaw left / right; G suction on, H release; Enter ends the episode
and keeps the demonstration ('done'), Backspace or Esc ends and discards it ('discard').
"""

from __future__ import annotations

import numpy as np

from forcediff.hardware.teleop import TeleopCommand

_AXES = {"w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0),
         "r": (2, 1.0), "f": (2, -1.0), "q": (3, 1.0), "e": (3, -1.0)}


class KeyboardInput:
    """``poll()`` consumes pending pygame KEYDOWN/KEYUP events (other events stay queued for
    the window) and returns the command for the keys currently held."""

    def __init__(self):
        import pygame

        self.pg = pygame
        self.held: set[str] = set()

    def poll(self) -> TeleopCommand:
        pg = self.pg
        suction, end = None, None
        for ev in pg.event.get((pg.KEYDOWN, pg.KEYUP)):
            name = pg.key.name(ev.key)
            if ev.type == pg.KEYDOWN:
                self.held.add(name)
                if name == "g":
                    suction = True
                elif name == "h":
                    suction = False
                elif name in ("return", "enter"):
                    end = "done"
                elif name in ("backspace", "escape"):
                    end = "discard"
            else:
                self.held.discard(name)
        v = np.zeros(4)
        for k in self.held:
            if k in _AXES:
                i, s = _AXES[k]
                v[i] += s
        return TeleopCommand(np.clip(v, -1, 1), suction, end)

    def close(self) -> None:
        pass
