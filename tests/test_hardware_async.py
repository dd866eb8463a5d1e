"""AsyncChunkAgent: inference overlapped with execution, late chunks skip past steps."""

from __future__ import annotations

import time

import numpy as np

from forcediff.hardware.async_agent import AsyncChunkAgent, expected_lead
from forcediff.rollout import run_episode


class ClockEnv:
    """Each step takes ``dt`` of wall time (like the 10 Hz robot); tcp_pose[0] = step index."""

    source = "sim"

    def __init__(self, dt=0.02):
        self.dt = dt

    def _obs(self):
        pose = np.array([self.t, 0, 0, 0, 0, 0, 1], np.float32)
        return {"camera": np.zeros((128, 128, 3), np.uint8), "tactile": np.zeros((2, 49, 3), np.float32),
                "wrench": np.zeros(6, np.float32), "tcp_pose": pose, "pressure": np.zeros(1, np.float32)}

    def reset(self, seed=None):
        self.t = 0
        self.executed = []
        return self._obs(), {"outcome": "running"}

    def step(self, action):
        time.sleep(self.dt)
        self.executed.append((self.t, float(action[0])))
        self.t += 1
        return self._obs(), 0.0, False, False, {"outcome": "running"}


class SlowChunker:
    """Chunk of 8 whose action i is labelled with the step it is meant for (obs step + i)."""

    name, version, n_obs_steps = "slow", "1", 2

    def __init__(self, latency_s):
        self.latency_s = latency_s
        self.calls = 0

    def reset(self, seed):
        self.calls = 0

    def act(self, obs, info):
        self.calls += 1
        time.sleep(self.latency_s)
        s = float(obs["tcp_pose"][-1, 0])
        a = np.zeros((8, 8), np.float32)
        a[:, 0] = s + np.arange(8)
        a[:, 6] = 1.0
        return a


def test_every_executed_action_is_the_one_planned_for_its_step():
    env = ClockEnv(dt=0.01)
    agent = AsyncChunkAgent(SlowChunker(latency_s=0.025), lead_steps=6)
    run_episode(env, agent, seed=0, max_steps=60, record=False)
    assert len(env.executed) == 60
    for step, label in env.executed:
        assert label == step  # late chunks skipped exactly the steps already past
    assert agent.stalls == 0  # the arm never waited for inference
    assert agent.skipped > 0 and min(agent.latencies) >= 1
    assert agent.agent.calls < 60 / 2  # chunks, not one inference per step
    agent.close()


def test_adaptive_lead_learns_the_latency():
    env = ClockEnv(dt=0.01)
    agent = AsyncChunkAgent(SlowChunker(latency_s=0.025))
    run_episode(env, agent, seed=0, max_steps=80, record=False)
    assert all(label == step for step, label in env.executed)
    assert agent.lead >= 3 and agent.stalls <= 3  # only while learning the latency
    agent.reset(1)
    assert agent.t == 0 and agent.stalls == 0
    agent.close()
    assert expected_lead(0.25, 0.1) == 3
