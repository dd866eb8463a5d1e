"""One rollout loop for every agent (scripted expert, trained policy, teleoperator) and every
backend (the MuJoCo simulator, the real robot).

Agents and environments meet only through the schema (:mod:`forcediff.schema`) and the
gymnasium-style ``reset`` / ``step``. The environment owns the one
:class:`~forcediff.safety.ImpulseMonitor` and reports the outcome in ``info["outcome"]``;
this loop runs no second monitor.

The loop of one episode is :func:`episode_loop`, a generator that asks for its action chunks:
:func:`run_episode` answers with ``agent.act``, :func:`run_lockstep` steps several episodes
(one env each) side by side and answers all their requests with one batched call
(:class:`BatchAgent`), so batched evaluation runs the same episode logic.

Time alignment of a recorded episode of T steps: ``obs[t]`` is what the agent saw before
``action[t]`` was executed. Traces for analysis hold the T + 1 observations (the last one is
the observation after the final action, which can carry the force that ended the episode).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Generator, Mapping, Protocol, runtime_checkable

import numpy as np

from forcediff.arguments import checked_int
from forcediff.guard import GentlenessGuard, GuardConfig
from forcediff.handoff import ExecutionConfig, chunk_jumps
from forcediff.safety import Outcome, net_force, peak_taxel_force
from forcediff.schema import (
    ACTION_DIM,
    ACTION_KEY,
    CONTROL_HZ,
    MAX_EPISODE_STEPS,
    OBS_KEYS,
    PERCEPTION_KEYS,
    POSE_POS,
    binary_pressure,
)

ROLLOUT_FORMAT_VERSION = 1


@runtime_checkable
class Agent(Protocol):
    """What the rollout loop needs from an agent.

    Attributes:
        name: short identifier stored in episode metadata.
        version: version string stored in episode metadata.
        n_obs_steps: observation frames ``act`` receives (1 for reactive agents).

    Optional: ``perception_keys``, perception keys (:data:`~forcediff.schema.PERCEPTION_KEYS`)
    the agent reads beside the schema's observations (a demonstrator's stand-in for what a person
    sees; the loop asks the env for them and never records them; no policy names any).

    Optional, for an agent that joins chunks itself and returns one action per call
    (:class:`~forcediff.hardware.async_agent.AsyncChunkAgent`): ``chunk_starts`` (steps at which
    a newly arrived chunk began to act) and ``execution`` (its
    :class:`~forcediff.handoff.ExecutionConfig`); the episode's ``chunk_start`` trace and
    ``handoff`` then come from them.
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
        outcome: success, timeout, excessive_force or fault (a sensor reported an impossible
            value; the environment stopped the episode).
        success_time: s of episode time at success (release of the target), else None.
        n_steps: actions executed (T).
        sim_time: episode time at the end, s.
        wall_time: wall-clock duration, s.
        traces: per-step signals for analysis. ``f_net`` (T+1,) measured net force, N;
            ``f_peak`` (T+1,) measured peak taxel force, N; ``tcp_pos`` (T+1, 3) m, cabinet
            frame; ``grasp`` (T+1,) bool, the binary grasp signal (line pressure below
            :data:`~forcediff.schema.GRASP_PRESSURE_KPA`); ``target_held`` (T+1,) bool, the
            target held by the cup (only where the env reports privileged state: the
            simulator); ``action`` (T, 8) the executed actions (after the guard, when on);
            ``i_net``, ``i_peak`` (T,) the env monitor's impulses after each step, N·s;
            ``chunk_start`` (T,) bool, True where a newly arrived chunk began to act.
        episode: recorded arrays (key -> (T, ...)) per the schema, when recording.
        meta: episode metadata (as stored in a replay buffer).
        limit: which limit fired for excessive_force ('net', 'peak'), else None.
        execution: how the actions were executed: ``handoff`` mode, ``chunks`` (agent
            chunks used), the chunk-boundary jumps of :func:`forcediff.handoff.chunk_jumps`
            (mm) and, with the guard on, ``guard_active_steps`` / ``guard_reverse_steps``.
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
    execution: dict[str, Any] = field(default_factory=dict)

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
    """The last ``n`` observations, padded at the start by repeating the first frame; the
    schema's observation keys, plus the perception keys in ``perception_keys``."""

    def __init__(self, n: int, perception_keys: tuple[str, ...] = ()):
        if n < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n}")
        self.n = n
        self.keys = OBS_KEYS + tuple(perception_keys)
        self._frames: deque = deque(maxlen=n)

    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        self._frames.clear()
        for _ in range(self.n):
            self._frames.append(obs)

    def push(self, obs: Mapping[str, np.ndarray]) -> None:
        self._frames.append(obs)

    def stacked(self) -> dict[str, np.ndarray]:
        """key -> (n, *shape), oldest first. Raises RuntimeError when a frame in the window
        was not rendered (``obs["camera"]`` None: see :meth:`CabinetEnv.skip_camera_once`)."""
        keys = [k for k in self.keys if k in self._frames[-1]]
        for k in keys:
            if any(f[k] is None for f in self._frames):
                raise RuntimeError(f"observation '{k}' was skipped for a step the agent reads; "
                                   "the rollout loop's camera schedule is wrong")
        return {k: np.stack([f[k] for f in self._frames]) for k in keys}


def perception_keys_of(agent, env) -> tuple[str, ...]:
    """The perception keys (:data:`~forcediff.schema.PERCEPTION_KEYS`) ``agent`` reads (its
    ``perception_keys``, default none: no policy reads any), after asking ``env`` to produce
    them (``env.enable_perception``); ValueError when ``env`` cannot."""
    keys = tuple(getattr(agent, "perception_keys", ()) or ())
    if not keys:
        return ()
    unknown = [k for k in keys if k not in PERCEPTION_KEYS]
    if unknown:
        raise ValueError(f"agent '{getattr(agent, 'name', agent)}' asks for unknown perception key(s) "
                         f"{unknown}; the schema has {list(PERCEPTION_KEYS)}")
    enable = getattr(env, "enable_perception", None)
    if enable is None:
        raise ValueError(f"agent '{getattr(agent, 'name', agent)}' reads {list(keys)}, which "
                         f"{type(env).__name__} cannot produce (no enable_perception)")
    enable(keys)
    return keys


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
                guard: GuardConfig | None = None, execution: ExecutionConfig | None = None,
                skip_unread_camera: bool = True) -> EpisodeResult:
    """Run one episode of ``agent`` on ``env`` and (optionally) record it.

    Args:
        env: gymnasium-style environment producing schema observations; ``info`` carries
            ``outcome`` (a terminal outcome already in ``reset``'s info ends the episode with
            no step), and may carry ``success_time``, ``sim_time`` and ``impulse``.
        agent: see :class:`Agent`.
        seed: scene seed for ``env.reset(seed=seed)``.
        buffer: a :class:`~forcediff.data.replay_buffer.ReplayBuffer` to append the episode
            to (atomically), subject to ``record_if`` (default: always).
        record: keep the episode's arrays in the result (needed for ``buffer``).
        meta: extra metadata stored with the episode.
        max_steps: stop (as timeout) after this many actions (>= 1); default the task's 120 s.
        latency_steps: simulated inference latency in control steps. While a chunk is being
            computed the previous command is held; the chunk's first ``latency_steps``
            actions, already in the past when it arrives, are skipped. 0 = synchronous.
        on_step: callback ``(obs, info)`` after every step (videos, viewers).
        guard: the gentleness guard's settings (:class:`forcediff.guard.GuardConfig`); when
            ``enabled`` every action passes :meth:`~forcediff.guard.GentlenessGuard.filter`
            before ``env.step``. None = off.
        execution: how chunks join (:class:`forcediff.handoff.ExecutionConfig`); None =
            ``handoff="none"``, whole chunks.
        skip_unread_camera: with whole chunks, nothing recorded and no ``on_step``, do not
            render the camera frames no observation history will hold (6 of every 8 steps
            for 8-action chunks and 2 observation steps), when ``env`` offers
            ``skip_camera_once`` (the simulator does). The episode is the same either way:
            rendering changes neither physics nor sensor noise.

    Returns:
        An :class:`EpisodeResult`.
    """
    if buffer is not None and not record:
        raise ValueError("buffer given but record=False: nothing to append")
    loop = episode_loop(env, agent, seed, record=record, meta=meta, max_steps=max_steps,
                        latency_steps=latency_steps, on_step=on_step, guard=guard, execution=execution,
                        skip_unread_camera=skip_unread_camera)
    try:
        request = next(loop)
        while True:
            request = loop.send(agent.act(*request))
    except StopIteration as stop:
        result: EpisodeResult = stop.value
    if buffer is not None and result.n_steps > 0 and (record_if is None or record_if(result)):
        buffer.add_episode(result.episode, meta=result.meta)
    return result


ChunkRequest = tuple[dict[str, np.ndarray], Mapping[str, Any]]
"""What an episode needs to go on: (observation history key -> (n_obs_steps, ...), latest info)."""


class EpisodeTrace:
    """What one episode records while it runs: the observations before each action (when
    ``record``), the actions, and per observation the measured forces, the TCP position and
    the monitor's impulses (see :class:`EpisodeResult` for shapes and units)."""

    def __init__(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any], record: bool):
        self.record = record
        self.rec_obs: dict[str, list] = {k: [] for k in OBS_KEYS if k in obs}
        self.actions: list[np.ndarray] = []
        self.f_net: list[float] = []
        self.f_peak: list[float] = []
        self.tcp_pos: list[np.ndarray] = []
        self.grasp: list[bool] = []
        self.target_held: list[bool] | None = []
        self.i_net: list[float] = []
        self.i_peak: list[float] = []
        self.chunk_start: list[bool] = []
        self.observed(obs, info)

    def observed(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        """One observation's forces (the values the env's monitor judged, ``info["impulse"]``;
        computed here only for an env without one), TCP position, binary grasp signal and,
        where the env reports it (the simulator's ``info["privileged"]``), whether the target
        is held."""
        status = info.get("impulse")
        if status is not None:
            self.f_net.append(float(status.f_net_now))
            self.f_peak.append(float(status.f_peak_now))
        else:
            self.f_net.append(float(net_force(obs["wrench"])))
            self.f_peak.append(float(peak_taxel_force(obs["tactile"])))
        self.tcp_pos.append(np.asarray(obs["tcp_pose"][POSE_POS], dtype=np.float64))
        self.grasp.append(bool(binary_pressure(np.asarray(obs["pressure"]).reshape(-1)[0]) > 0.5))
        priv = info.get("privileged")
        if self.target_held is not None:
            if isinstance(priv, Mapping) and "target_held" in priv:
                self.target_held.append(bool(priv["target_held"]))
            else:   # a backend without privileged state (the real robot): no such trace
                self.target_held = None

    def acted(self, obs: Mapping[str, np.ndarray], action: np.ndarray, chunk_start: bool = False) -> None:
        """The action about to be executed on observation ``obs`` (``chunk_start``: the first
        step a newly arrived chunk acts on)."""
        if self.record:
            for k in self.rec_obs:
                self.rec_obs[k].append(obs[k])
        self.actions.append(action)
        self.chunk_start.append(bool(chunk_start))

    @property
    def n_chunks(self) -> int:
        """Chunks that began to act so far."""
        return sum(self.chunk_start)

    def stepped(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        """The observation and info the step returned."""
        self.observed(obs, info)
        status = info.get("impulse")
        self.i_net.append(float(getattr(status, "i_net", np.nan)))
        self.i_peak.append(float(getattr(status, "i_peak", np.nan)))

    def result(self, env, agent, seed: int | None, info: Mapping[str, Any], outcome: Outcome,
               meta: Mapping[str, Any] | None, wall0: float,
               execution: Mapping[str, Any] | None = None) -> EpisodeResult:
        """The :class:`EpisodeResult` of the finished episode (``outcome`` final)."""
        t = len(self.actions)
        sim_time = float(info.get("sim_time", t / CONTROL_HZ))
        success_time = info.get("success_time") if outcome == Outcome.SUCCESS else None
        status = info.get("impulse")
        limit = getattr(status, "limit", None) if outcome == Outcome.EXCESSIVE_FORCE else None
        episode = None
        if self.record:
            episode = {k: np.stack(v) for k, v in self.rec_obs.items()} if t else {}
            episode[ACTION_KEY] = (np.stack(self.actions).astype(np.float32) if t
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
        return EpisodeResult(
            seed=seed, outcome=outcome,
            success_time=None if success_time is None else float(success_time),
            n_steps=t, sim_time=sim_time, wall_time=time.perf_counter() - wall0,
            traces={"f_net": np.asarray(self.f_net), "f_peak": np.asarray(self.f_peak),
                    "tcp_pos": np.stack(self.tcp_pos), "grasp": np.asarray(self.grasp, dtype=bool),
                    **({} if self.target_held is None
                       else {"target_held": np.asarray(self.target_held, dtype=bool)}),
                    "action": (np.stack(self.actions) if t else np.zeros((0, ACTION_DIM), np.float32)),
                    "i_net": np.asarray(self.i_net), "i_peak": np.asarray(self.i_peak),
                    "chunk_start": np.asarray(self.chunk_start, dtype=bool)},
            episode=episode, meta=full_meta, limit=limit,
            execution={**dict(execution or {}), "chunks": self.n_chunks,
                       **chunk_jumps(np.reshape(self.actions, (-1, ACTION_DIM)), self.chunk_start)})


def episode_loop(env, agent: Agent, seed: int | None = None, *,
                 reset: Callable[[int | None], None] | None = None, record: bool = True,
                 meta: Mapping[str, Any] | None = None, max_steps: int | None = None,
                 latency_steps: int = 0, on_step: Callable[[dict, dict], None] | None = None,
                 guard: GuardConfig | None = None, execution: ExecutionConfig | None = None,
                 skip_unread_camera: bool = True,
                 ) -> Generator[ChunkRequest, np.ndarray, EpisodeResult]:
    """The rollout loop of one episode, as a generator that asks for its action chunks.

    It yields a :data:`ChunkRequest` ``(obs_history, info)`` whenever the episode needs a new
    chunk and must be sent the chunk (k, 8); it returns the :class:`EpisodeResult`
    (``StopIteration.value``). :func:`run_episode` answers every request with ``agent.act``;
    :func:`run_lockstep` answers the requests of several episodes with one batched call.

    Args:
        env, seed, record, meta, max_steps, latency_steps, on_step, guard, execution,
            skip_unread_camera: as :func:`run_episode`.
        agent: supplies ``n_obs_steps``, ``name`` and ``version`` (metadata); it does not act here.
        reset: called with ``seed`` right after ``env.reset`` (default ``agent.reset``); a
            batched agent passes its per-episode reset.
    """
    max_steps = MAX_EPISODE_STEPS if max_steps is None else checked_int("max_steps", max_steps, 1)
    latency_steps = checked_int("latency_steps", latency_steps, 0)
    execution = execution if execution is not None else ExecutionConfig()
    wall0 = time.perf_counter()
    perception = perception_keys_of(agent, env)    # before reset: its observation holds them too
    obs, info = env.reset(seed=seed)
    (agent.reset if reset is None else reset)(seed)
    history = ObsHistory(int(getattr(agent, "n_obs_steps", 1)), perception)
    history.reset(obs)
    trace = EpisodeTrace(obs, info, record)
    gentle = GentlenessGuard(guard) if guard is not None and guard.enabled else None
    # an environment may end the episode at reset (a sensor fault on the first reading)
    terminated = _outcome_of(info, False, False) != Outcome.RUNNING
    truncated = False

    skip_camera = getattr(env, "skip_camera_once", None)
    if not (skip_unread_camera and execution.handoff == "none" and not record and on_step is None):
        skip_camera = None
    n_read = history.n

    def do_step(action: np.ndarray, chunk_start: bool, steps_to_ask: int | None = None) -> None:
        """Execute ``action``; ``steps_to_ask``: how many steps follow before the next chunk
        request (None: unknown), so whether this step's observation will be read."""
        nonlocal obs, info, terminated, truncated
        if gentle is not None:
            action = gentle.filter(action, obs, info)
        trace.acted(obs, action, chunk_start)
        if skip_camera is not None and steps_to_ask is not None and steps_to_ask >= n_read:
            skip_camera()
        obs, _, terminated, truncated, info = env.step(action)
        history.push(obs)
        trace.stepped(obs, info)
        if on_step is not None:
            on_step(obs, info)

    def done() -> bool:
        return terminated or truncated or len(trace.actions) >= max_steps

    def ask() -> ChunkRequest:
        return history.stacked(), info

    execute = _whole_chunks if execution.handoff == "none" else _planned_chunks
    yield from execute(ask, do_step, done, lambda: len(trace.actions), agent.name, latency_steps, execution)
    outcome = _outcome_of(info, terminated, truncated)
    if outcome == Outcome.RUNNING:  # stopped by max_steps
        outcome = Outcome.TIMEOUT
    starts = getattr(agent, "chunk_starts", None)
    if starts is not None:   # an agent that joins chunks itself and hands out single actions
        starts = set(starts)
        trace.chunk_start = [t in starts for t in range(len(trace.actions))]
    executed = {"handoff": getattr(getattr(agent, "execution", None), "handoff", execution.handoff)}
    if gentle is not None:
        executed.update(guard_active_steps=gentle.active_steps, guard_reverse_steps=gentle.reverse_steps)
    return trace.result(env, agent, seed, info, outcome, meta, wall0, executed)


def _whole_chunks(ask, do_step, done, steps, name: str, latency_steps: int,
                  execution: ExecutionConfig):
    """``handoff="none"``: each chunk executed whole, then the next requested. With a latency,
    the previous command is held while a chunk is computed and the chunk's first
    ``latency_steps`` actions (already past when it arrives) are skipped."""
    held_action: np.ndarray | None = None
    while not done():
        chunk = _check_chunk((yield ask()), name)
        held = latency_steps if latency_steps and held_action is not None else 0
        chunk = chunk[held:]
        for j in range(held):
            if done():
                break
            do_step(held_action, False, held - j - 1 + len(chunk))
        for i, action in enumerate(chunk):
            if done():
                break
            do_step(action, i == 0, len(chunk) - i - 1)
            held_action = action


def _planned_chunks(ask, do_step, done, steps, name: str, latency_steps: int,
                    execution: ExecutionConfig):
    """``handoff`` ``ensemble`` / ``blend``: a :class:`~forcediff.handoff.ChunkPlan` says when
    to request a chunk and what to execute. With a latency, a chunk requested at step s joins
    the plan at step s + ``latency_steps`` (its past actions skipped); the first chunk of an
    episode has no latency (nothing to overlap with), and a step no chunk covers holds the
    previous command."""
    plan = execution.plan()
    pending: tuple[np.ndarray, int, int] | None = None
    held_action: np.ndarray | None = None
    while not done():
        t = steps()
        lead = latency_steps if plan.n_chunks else 0
        if pending is None and plan.wants_chunk(t, lead):
            pending = (_check_chunk((yield ask()), name), t, t + lead)
        arrived = pending is not None and pending[2] <= t
        if arrived:
            plan.add(pending[0], pending[1], t)
            pending = None
        action = plan.action(t)
        if action is None:
            action = held_action
        do_step(action, arrived)
        held_action = action


@runtime_checkable
class BatchAgent(Protocol):
    """An agent that acts for several episodes at once: one batched inference per chunk boundary.

    Each episode runs in a *slot* (0 .. n_slots − 1); the agent keeps per-slot state (e.g. the
    sampling-noise generator) so that an episode's actions do not depend on its batch.
    """

    name: str
    version: str
    n_obs_steps: int

    def reset_slot(self, slot: int, seed: int | None) -> None:
        """Start a new episode in ``slot`` (scene seed, when known)."""

    def act_batch(self, slots: list[int], histories: list[Mapping[str, np.ndarray]],
                  infos: list[Mapping[str, Any]]) -> list[np.ndarray]:
        """One chunk (k, 8) per slot, in the order of ``slots`` (arguments as :meth:`Agent.act`)."""


@dataclass
class LockstepEpisode:
    """One episode for :func:`run_lockstep`.

    Attributes:
        agent: a :class:`BatchAgent` (may serve several slots) or an :class:`Agent` (one slot).
        seed: scene seed.
        on_done: called with the :class:`EpisodeResult` when the episode ends.
        options: keyword arguments of :func:`episode_loop` (record, meta, max_steps,
            latency_steps, on_step, guard, execution).
    """

    agent: Any
    seed: int | None
    on_done: Callable[[EpisodeResult], None]
    options: dict[str, Any] = field(default_factory=dict)


def run_lockstep(envs, next_episode: Callable[[int], LockstepEpisode | None],
                 on_round: Callable[[int], None] | None = None) -> int:
    """Run episodes on ``len(envs)`` environments in lockstep, batching the agents' inference.

    Every slot (one env each) runs :func:`episode_loop`; at each round all running episodes
    ask for their next chunk, and the requests of episodes that share a :class:`BatchAgent` are
    answered by one ``act_batch`` call. A slot whose episode ends asks ``next_episode(slot)``
    for its next one (``None``: no more work); the run ends when every slot is idle.
    ``on_round``, if given, is called with the number of running episodes before each round's
    inference (e.g. to give a worker more threads once its peers are done).

    Returns:
        The number of episodes run.
    """
    active: dict[int, tuple[LockstepEpisode, Generator, ChunkRequest]] = {}
    n_done = 0

    def start(slot: int) -> None:
        nonlocal n_done
        while (ep := next_episode(slot)) is not None:
            reset = getattr(ep.agent, "reset_slot", None)
            loop = episode_loop(envs[slot], ep.agent, ep.seed, **ep.options,
                                reset=None if reset is None else (lambda s, r=reset: r(slot, s)))
            try:
                active[slot] = (ep, loop, next(loop))
                return
            except StopIteration as stop:   # ended before its first chunk (max_steps=0)
                n_done += 1
                ep.on_done(stop.value)

    for slot in range(len(envs)):
        start(slot)
    while active:
        if on_round is not None:
            on_round(len(active))
        groups: dict[int, list[int]] = {}
        for slot, (ep, _, _) in active.items():
            groups.setdefault(id(ep.agent), []).append(slot)
        for slots in groups.values():
            agent = active[slots[0]][0].agent
            requests = [active[s][2] for s in slots]
            if hasattr(agent, "act_batch"):
                chunks = agent.act_batch(slots, [r[0] for r in requests], [r[1] for r in requests])
            elif len(slots) == 1:
                chunks = [agent.act(*requests[0])]
            else:
                raise ValueError(f"agent '{agent.name}' serves slots {slots} at once but has no "
                                 "act_batch; give each slot its own agent")
            if len(chunks) != len(slots):
                raise ValueError(f"agent '{agent.name}' returned {len(chunks)} chunks for {len(slots)} slots")
            for slot, chunk in zip(slots, chunks):
                ep, loop, _ = active[slot]
                try:
                    active[slot] = (ep, loop, loop.send(chunk))
                except StopIteration as stop:
                    del active[slot]
                    n_done += 1
                    ep.on_done(stop.value)
                    start(slot)
    return n_done
