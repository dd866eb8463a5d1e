"""Simulator: scene generator, MuJoCo cabinet model, sensors, suction and the gymnasium env.

Importing this package picks a headless OpenGL backend (MUJOCO_GL, see :mod:`.gl`) before
MuJoCo is imported and registers ``forcediff/CabinetRetrieval-v0``.
"""

from forcediff.sim.gl import select_gl_backend

GL_BACKEND = select_gl_backend()

import gymnasium as _gym  # noqa: E402

from forcediff.sim.env import CabinetEnv, NoiseConfig  # noqa: E402
from forcediff.sim.lookahead import SimState  # noqa: E402
from forcediff.sim.scene import Scene, render_schematic, sample_scene  # noqa: E402

ENV_ID = "forcediff/CabinetRetrieval-v0"
if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="forcediff.sim.env:CabinetEnv",
                  max_episode_steps=None, disable_env_checker=False)

__all__ = ["CabinetEnv", "NoiseConfig", "SimState", "Scene", "sample_scene", "render_schematic",
           "ENV_ID", "GL_BACKEND"]
