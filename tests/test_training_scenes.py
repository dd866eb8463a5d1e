"""experiments/training_scenes.py: a policy closed loop on its own demonstrations' scenes."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from forcediff.schema import make_action

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("training_scenes", ROOT / "experiments" / "training_scenes.py")
training_scenes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(training_scenes)


class SceneSpy:
    """Holds still in front of the shelf and notes the scene (seed, target x, y) of every
    episode it acts in."""

    name, version, n_obs_steps = "spy", "1", 1

    def __init__(self, env):
        self.env, self.scenes, self.fresh = env, [], False

    def reset(self, seed):
        self.fresh = True

    def act(self, obs, info):
        if self.fresh:
            scene = self.env.scene
            self.scenes.append((scene.seed, scene.target.x, scene.target.y))
            self.fresh = False
        return make_action([-0.10, 0.0, 0.06], 0.0, False)[None]


def test_episode_ranges_parse_and_refuse_nonsense():
    assert training_scenes.episode_range("0-3") == [0, 1, 2, 3]
    assert training_scenes.episode_range("3,5-6,9") == [3, 5, 6, 9]
    for bad in ("a-b", "4-2", "-1"):
        with pytest.raises(argparse.ArgumentTypeError):
            training_scenes.episode_range(bad)


def test_each_demonstration_scene_is_replayed_with_its_own_seed():
    from forcediff.sim import CabinetEnv
    from forcediff.sim.scene import sample_scene

    env = CabinetEnv(sensor_noise=False, camera=False)
    agent = SceneSpy(env)
    demos = {4: {"seed": 17, "outcome": "success", "length": 300},
             9: {"seed": 23, "outcome": "success", "length": 250}}
    rows = training_scenes.replay_scenes(env, agent, demos, max_steps=3)
    assert [r["episode"] for r in rows] == [4, 9] and [r["seed"] for r in rows] == [17, 23]
    assert [r["outcome"] for r in rows] == ["timeout", "timeout"] and all(r["n_steps"] == 3 for r in rows)
    assert [r["demo_steps"] for r in rows] == [300, 250]
    assert all(np.isfinite(r["max_f_net"]) and r["max_f_net"] >= 0 for r in rows)
    # the env was reset in exactly those scenes, in that order
    want = [sample_scene(seed, env.n_obstacles) for seed in (17, 23)]
    assert agent.scenes == [(w.seed, w.target.x, w.target.y) for w in want]
    assert training_scenes.table_row(rows[0]).startswith("| 4 | 17 | success | 300 | timeout | 3 |")
