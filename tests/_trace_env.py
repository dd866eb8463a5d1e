"""A gymnasium environment that replays constructed force traces through the real
ImpulseMonitor: lets rollout and collection logic be tested against known answers
(which step a limit fires, which seeds succeed) in milliseconds."""

from __future__ import annotations

import numpy as np

from forcediff.safety import ImpulseMonitor, Outcome, classify_outcome
from forcediff.schema import CONTROL_DT, OBS_FIELDS


class ForceTraceEnv:
    """Replays ``net_trace[t]`` (N along -x of the wrench) and ``peak_trace[t]`` (N on one
    taxel, normal) at step t. Seeds whose value is in ``success_seeds`` succeed at
    ``success_step``; the TCP x position follows the commanded action. ``pressure_trace[t]``
    (kPa) is the line pressure at step t (0 beyond it); with ``held_trace`` the info carries
    ``privileged["target_held"] = held_trace[t]``, as the simulator's does."""

    source = "sim"

    def __init__(self, net_trace=(), peak_trace=(), success_seeds=(), success_step=10,
                 max_steps=None, success_every=None, step_sleep=0.0, pressure_trace=(),
                 held_trace=None, **ignored):
        self.pressure_trace = np.asarray(pressure_trace, dtype=np.float64)
        self.held_trace = None if held_trace is None else np.asarray(held_trace, dtype=bool)
        self.success_every = success_every
        self.step_sleep = float(step_sleep)
        self.net_trace = np.asarray(net_trace, dtype=np.float64)
        self.peak_trace = np.asarray(peak_trace, dtype=np.float64)
        self.success_seeds = set(success_seeds)
        self.success_step = int(success_step)
        self.max_steps = max_steps
        self.monitor = ImpulseMonitor()
        self.unwrapped = self

    def _obs(self):
        t = self.t
        obs = {k: np.zeros(f.shape, f.dtype) for k, f in OBS_FIELDS.items()}
        obs["camera"][..., 0] = (self.seed or 0) % 256
        obs["wrench"][0] = -(self.net_trace[t] if t < len(self.net_trace) else 0.0)
        obs["tactile"][0, 24, 2] = -(self.peak_trace[t] if t < len(self.peak_trace) else 0.0)
        obs["tcp_pose"][:3] = self.pos
        obs["tcp_pose"][6] = 1.0
        obs["pressure"][0] = self.pressure_trace[t] if t < len(self.pressure_trace) else 0.0
        return obs

    def _privileged(self, info):
        if self.held_trace is not None:
            t = min(self.t, len(self.held_trace) - 1)
            info["privileged"] = {"target_held": bool(self.held_trace[t])}
        return info

    def reset(self, seed=None, options=None):
        self.seed, self.t = seed, 0
        self.pos = np.zeros(3, np.float32)
        self.monitor.reset()
        return self._obs(), self._privileged({"outcome": Outcome.RUNNING.value, "sim_time": 0.0})

    def step(self, action):
        self.t += 1
        self.pos = np.asarray(action[:3], np.float32)
        obs = self._obs()
        status = self.monitor.update(obs["wrench"], obs["tactile"])
        if self.step_sleep:
            import time

            time.sleep(self.step_sleep)
        lucky = self.seed in self.success_seeds or (
            self.success_every and self.seed is not None and self.seed % self.success_every == 0)
        succeeded = bool(lucky) and self.t >= self.success_step
        limit_s = self.max_steps * CONTROL_DT if self.max_steps else 120.0
        outcome = classify_outcome(succeeded, status.exceeded, self.t * CONTROL_DT, limit_s)
        info = {"outcome": outcome.value, "impulse": status, "sim_time": self.t * CONTROL_DT,
                "success_time": self.t * CONTROL_DT if outcome == Outcome.SUCCESS else None}
        terminated = outcome in (Outcome.SUCCESS, Outcome.EXCESSIVE_FORCE)
        truncated = outcome == Outcome.TIMEOUT
        return obs, 0.0, terminated, truncated, self._privileged(info)

    def close(self):
        pass


class CountingAgent:
    """Moves +1 mm in x per step, returns chunks of ``chunk`` actions; logs its inputs."""

    name, version = "counting", "1"

    def __init__(self, chunk=8, n_obs_steps=2, env=None):
        self.chunk, self.n_obs_steps = chunk, n_obs_steps
        self.calls = []

    def reset(self, seed):
        self.k = 0
        self.calls = []

    def act(self, obs_history, info):
        self.calls.append({k: v.copy() for k, v in obs_history.items()})
        out = np.zeros((self.chunk, 8), np.float32)
        for i in range(self.chunk):
            self.k += 1
            out[i, 0] = 0.001 * self.k
            out[i, 6] = 1.0
        return out


class BatchCountingAgent:
    """CountingAgent for several episodes at once (a :class:`forcediff.rollout.BatchAgent`): one
    counter per slot; logs the slots of every ``act_batch`` call."""

    name, version, n_obs_steps = "batch_counting", "1", 2

    def __init__(self, chunk=8, env=None):
        self.chunk = chunk
        self.k: dict[int, int] = {}
        self.batches: list[list[int]] = []

    def reset_slot(self, slot, seed):
        self.k[slot] = 0

    def act_batch(self, slots, histories, infos):
        self.batches.append(list(slots))
        out = []
        for slot in slots:
            chunk = np.zeros((self.chunk, 8), np.float32)
            for i in range(self.chunk):
                self.k[slot] += 1
                chunk[i, 0] = 0.001 * self.k[slot]
                chunk[i, 6] = 1.0
            out.append(chunk)
        return out


def trace_target_pose(seed) -> np.ndarray:
    """The privileged target pose of :class:`TargetTraceEnv` for ``seed``: xyz + quaternion xyzw."""
    s = int(seed or 0)
    return np.array([0.3 + 0.01 * s, -0.02 * s, 0.06, 0.0, 0.0, 0.0, 1.0])


class TargetTraceEnv(ForceTraceEnv):
    """:class:`ForceTraceEnv` whose reset info holds ``privileged["target_pose"]``
    (:func:`trace_target_pose`); counts its resets in the class attribute ``resets``."""

    resets = 0

    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        TargetTraceEnv.resets += 1
        info["privileged"] = {"target_pose": trace_target_pose(seed)}
        return obs, info
