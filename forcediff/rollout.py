"""One rollout loop for every agent (scripted expert, trained policy, teleoperator) and every
backend (the MuJoCo simulator, the real robot).

Agents and environments meet only through the schema (:mod:`forcediff.schema`) and the
gymnasium-style ``reset`` / ``step``. The environment owns the one
:class:`~forcediff.safety.ImpulseMonitor` and reports the outcome in ``info["outcome"]``;
this loop runs no second monitor.

Time alignment of a recorded episode of T steps: ``obs[t]`` is what the agent saw before
``action[t]`` was executed. Traces for analysis hold the T + 1 observations (the last one is
the observation after the final action, which can carry the force that ended the episode).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from forcediff.safety import Outcome, net_force, peak_taxel_force
from forcediff.schema import ACTION_DIM, ACTION_KEY, CONTROL_HZ, MAX_EPISODE_STEPS, OBS_KEYS, POSE_POS

ROLLOUT_FORMAT_VERSION = 1


@runtime_checkable
class Agent(Protocol):
    """What the rollout loop needs from an agent.

    Attributes:
        name: short identifier stored in episode metadata.
        version: version string stored in episode metadata.
        n_obs_steps: observation frames ``act`` receives (1 for reactive agents).
    """

    name: str
    version: str
    n_obs_steps: int

    def reset(self, seed: int | None) -> None:
        """Start a new episode (scene seed, when known)."""

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        """Return a chunk of k ≥ 1 actions (k, 8), executed at 10 Hz from the current step.

        Args:
            obs_history: key -> (n_obs_steps, *shape) raw schema arrays, oldest first; at
                t = 0 the history is padded by repeating the first frame.
            info: the environment's latest ``info`` (may hold privileged state in sim).
        """


@dataclass
class EpisodeResult:
    """What one episode produced.

    Attributes:
        seed: scene seed passed to ``env.reset``.
        outcome: success, timeout or excessive_force.
        success_time: s of episode time at success (release of the target), else None.
        n_steps: actions executed (T).
        sim_time: episode time at the end, s.
        wall_time: wall-clock duration, s.
        traces: per-step signals for analysis. ``f_net`` (T+1,) measured net force, N;
            ``f_peak`` (T+1,) measured peak taxel force, N; ``tcp_pos`` (T+1, 3) m, cabinet
            frame; ``action`` (T, 8); ``i_net``, ``i_peak`` (T,) the env monitor's impulses
            after each step, N·s.
        episode: recorded arrays (key -> (T, ...)) per the schema, when recording.
        meta: episode metadata (as stored in a replay buffer).
        limit: which limit fired for excessive_force ('net', 'peak'), else None.
    """

    seed: int | None
    outcome: Outcome
    success_time: float | None
    n_steps: int
    sim_time: float
    wall_time: float
    traces: dict[str, np.ndarray]
    episode: dict[str, np.ndarray] | None
    meta: dict[str, Any] = field(default_factory=dict)
    limit: str | None = None

    @property
    def success(self) -> bool:
        return self.outcome == Outcome.SUCCESS


def _check_chunk(chunk, agent_name: str) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float32)
    if chunk.ndim == 1:
        chunk = chunk[None]
    if chunk.ndim != 2 or chunk.shape[1] != ACTION_DIM or chunk.shape[0] < 1:
        raise ValueError(f"agent '{agent_name}' returned actions of shape {chunk.shape}; "
                         f"expected (k, {ACTION_DIM}) with k >= 1")
    if not np.all(np.isfinite(chunk)):
        raise ValueError(f"agent '{agent_name}' returned non-finite actions")
    return chunk


class ObsHistory:
    """The last ``n`` observations, padded at the start by repeating the first frame."""

    def __init__(self, n: int):
        if n < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n}")
        self.n = n
        self._frames: deque = deque(maxlen=n)

    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        self._frames.clear()
        for _ in range(self.n):
            self._frames.append(obs)

    def push(self, obs: Mapping[str, np.ndarray]) -> None:
        self._frames.append(obs)

    def stacked(self) -> dict[str, np.ndarray]:
        """key -> (n, *shape), oldest first."""
        keys = [k for k in OBS_KEYS if k in self._frames[-1]]
        return {k: np.stack([f[k] for f in self._frames]) for k in keys}


def _outcome_of(info: Mapping[str, Any], terminated: bool, truncated: bool) -> Outcome:
    value = info.get("outcome", Outcome.RUNNING.value)
    outcome = Outcome(value.value if isinstance(value, Outcome) else value)
    if outcome == Outcome.RUNNING and truncated:
        return Outcome.TIMEOUT
    if outcome == Outcome.RUNNING and terminated:
        raise RuntimeError("environment terminated the episode without reporting an outcome "
                           "in info['outcome']")
    return outcome


def run_episode(env, agent: Agent, seed: int | None = None, *, buffer=None,
                record: bool = True, record_if: Callable[[EpisodeResult], bool] | None = None,
                meta: Mapping[str, Any] | None = None, max_steps: int | None = None,
                latency_steps: int = 0, on_step: Callable[[dict, dict], None] | None = None,
                ) -> EpisodeResult:
    """Run one episode of ``agent`` on ``env`` and (optionally) record it.

    Args:
        env: gymnasium-style environment producing schema observations; ``info`` carries
            ``outcome``, and may carry ``success_time``, ``sim_time`` and ``impulse``.
        agent: see :class:`Agent`.
        seed: scene seed for ``env.reset(seed=seed)``.
        buffer: a :class:`~forcediff.data.replay_buffer.ReplayBuffer` to append the episode
            to (atomically), subject to ``record_if`` (default: always).
        record: keep the episode's arrays in the result (needed for ``buffer``).
        meta: extra metadata stored with the episode.
        max_steps: stop (as timeout) after this many actions; default the task's 120 s.
        latency_steps: simulated inference latency in control steps. While a chunk is being
            computed the previous command is held; the chunk's first ``latency_steps``
            actions, already in the past when it arrives, are skipped. 0 = synchronous.
        on_step: callback ``(obs, info)`` after every step (videos, viewers).

    Returns:
        An :class:`EpisodeResult`.
    """
    max_steps = MAX_EPISODE_STEPS if max_steps is None else int(max_steps)
    if latency_steps < 0:
        raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
    wall0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    agent.reset(seed)
    history = ObsHistory(int(getattr(agent, "n_obs_steps", 1)))
    history.reset(obs)

    rec_obs: dict[str, list] = {k: [] for k in OBS_KEYS if k in obs}
    actions: list[np.ndarray] = []
    f_net = [float(net_force(obs["wrench"]))]
    f_peak = [float(peak_taxel_force(obs["tactile"]))]
    tcp_pos = [np.asarray(obs["tcp_pose"][POSE_POS], dtype=np.float64)]
    i_net: list[float] = []
    i_peak: list[float] = []
    terminated = truncated = False
    held_action: np.ndarray | None = None
    t = 0

    def do_step(action: np.ndarray) -> None:
        nonlocal obs, info, terminated, truncated, t
        if record:
            for k in rec_obs:
                rec_obs[k].append(obs[k])
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        t += 1
        history.push(obs)
        f_net.append(float(net_force(obs["wrench"])))
        f_peak.append(float(peak_taxel_force(obs["tactile"])))
        tcp_pos.append(np.asarray(obs["tcp_pose"][POSE_POS], dtype=np.float64))
        status = info.get("impulse")
        i_net.append(float(getattr(status, "i_net", np.nan)))
        i_peak.append(float(getattr(status, "i_peak", np.nan)))
        if on_step is not None:
            on_step(obs, info)

    def done() -> bool:
        return terminated or truncated or t >= max_steps

    while not done():
        chunk = _check_chunk(agent.act(history.stacked(), info), agent.name)
        if latency_steps and held_action is not None:
            for _ in range(latency_steps):
                if done():
                    break
                do_step(held_action)
            chunk = chunk[latency_steps:]
        for action in chunk:
            if done():
                break
            do_step(action)
            held_action = action

    outcome = _outcome_of(info, terminated, truncated)
    if outcome == Outcome.RUNNING:  # stopped by max_steps
        outcome = Outcome.TIMEOUT
    sim_time = float(info.get("sim_time", t / CONTROL_HZ))
    success_time = info.get("success_time") if outcome == Outcome.SUCCESS else None
    status = info.get("impulse")
    limit = getattr(status, "limit", None) if outcome == Outcome.EXCESSIVE_FORCE else None

    episode = None
    if record:
        episode = {k: np.stack(v) for k, v in rec_obs.items()} if t else {}
        episode[ACTION_KEY] = (np.stack(actions).astype(np.float32) if t
                               else np.zeros((0, ACTION_DIM), np.float32))
    full_meta: dict[str, Any] = {
        "seed": None if seed is None else int(seed),
        "outcome": outcome.value,
        "length": t,
        "duration": sim_time,
        "success_time": None if success_time is None else float(success_time),
        "agent": str(getattr(agent, "name", type(agent).__name__)),
        "agent_version": str(getattr(agent, "version", "")),
        "source": str(getattr(getattr(env, "unwrapped", env), "source", "sim")),
        "rollout_version": ROLLOUT_FORMAT_VERSION,
    }
    full_meta.update(dict(meta or {}))
    result = EpisodeResult(
        seed=seed, outcome=outcome,
        success_time=None if success_time is None else float(success_time),
        n_steps=t, sim_time=sim_time, wall_time=time.perf_counter() - wall0,
        traces={"f_net": np.asarray(f_net), "f_peak": np.asarray(f_peak),
                "tcp_pos": np.stack(tcp_pos),
                "action": (np.stack(actions) if t else np.zeros((0, ACTION_DIM), np.float32)),
                "i_net": np.asarray(i_net), "i_peak": np.asarray(i_peak)},
        episode=episode, meta=full_meta, limit=limit)
    if buffer is not None:
        if not record:
            raise ValueError("buffer given but record=False: nothing to append")
        if t > 0 and (record_if is None or record_if(result)):
            buffer.add_episode(episode, meta=full_meta)
    return result
