"""Overlap inference with execution: :class:`AsyncChunkAgent` wraps a chunking agent (e.g.
:class:`forcediff.agents.PolicyAgent`) so that the next chunk is computed on a background
thread while the current one executes, and the arm never pauses between chunks.

Timing (in control steps): a chunk computed from the observation of step s covers steps
s, s+1, ... . Inference for the next chunk starts on the observation of step s when the
current chunk has ``lead`` actions left; it arrives at step a ≥ s, and its first a - s
actions — already in the past — are skipped ("a late chunk skips the steps already past").
``lead`` adapts to the measured latency (in steps) unless fixed. If the current chunk runs
out before the next arrives, the wrapper waits for it (counted in ``stalls``).

With ``execution.handoff`` ``ensemble`` or ``blend`` (:mod:`forcediff.handoff`) the chunks
join through the same :class:`~forcediff.handoff.ChunkPlan` as in the simulator's rollout: a
chunk is requested when the plan wants one ``lead`` steps ahead (``blend``: while
``blend_steps`` + ``lead`` actions remain; ``ensemble``: every ``ensemble_every`` steps, one
inference in flight at a time) and joins the plan at the step it arrives.

The wrapper returns one action per ``act`` call, so the rollout loop
(:func:`forcediff.rollout.run_episode`) hands it every observation and needs no change.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Mapping

import numpy as np

from forcediff.handoff import ExecutionConfig


class AsyncChunkAgent:
    """Args:
        agent: the wrapped agent (``act`` returns (k, 8) chunks, first action = current step).
        lead_steps: start the next inference when this many actions remain; None = adaptive
            (max measured latency in steps + 1, at least 1).
        max_chunk: use at most this many actions of each chunk (default: all).
        execution: how chunks join (default ``handoff="none"``: a new chunk replaces the plan).
    """

    def __init__(self, agent, lead_steps: int | None = None, max_chunk: int | None = None,
                 execution: ExecutionConfig | None = None):
        self.agent = agent
        self.name = f"async[{getattr(agent, 'name', type(agent).__name__)}]"
        self.version = str(getattr(agent, "version", ""))
        self.n_obs_steps = int(getattr(agent, "n_obs_steps", 1))
        self.fixed_lead = lead_steps
        self.max_chunk = max_chunk
        self.execution = execution if execution is not None else ExecutionConfig()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self._future: Future | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        self.t = 0
        self._plan: np.ndarray | None = None
        self._plan_start = 0
        self._submit_step = 0
        self.latencies: list[int] = []
        """Latency of each background chunk, control steps."""
        self.skipped = 0
        """Actions skipped because their step was already past when the chunk arrived."""
        self.stalls = 0
        """Steps at which execution had to wait for a chunk."""
        self.chunk_starts: list[int] = []
        """Steps at which a newly arrived chunk began to act."""
        self._chunk_plan = None if self.execution.handoff == "none" else self.execution.plan()

    @property
    def lead(self) -> int:
        if self.fixed_lead is not None:
            return max(1, int(self.fixed_lead))
        recent = self.latencies[-5:]
        return max(1, (max(recent) + 1) if recent else 1)

    def reset(self, seed: int | None) -> None:
        if self._future is not None:
            self._future.cancel()
            try:
                self._future.result()
            except Exception:  # noqa: BLE001 - a failed stale inference does not matter now
                pass
            self._future = None
        self.agent.reset(seed)
        self._reset_state()

    def _infer(self, obs_history, info) -> np.ndarray:
        chunk = np.asarray(self.agent.act(obs_history, info), dtype=np.float32)
        if chunk.ndim == 1:
            chunk = chunk[None]
        return chunk[: self.max_chunk] if self.max_chunk else chunk

    def _adopt(self, chunk: np.ndarray, start: int) -> bool:
        """Make ``chunk`` (first action = step ``start``) the plan if it still covers t."""
        past = self.t - start
        self.latencies.append(past)
        if past >= len(chunk):
            self.skipped += len(chunk)
            return False
        self.skipped += past
        self._plan, self._plan_start = chunk, start
        self.chunk_starts.append(self.t)
        return True

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        if self._chunk_plan is not None:
            return self._act_planned(obs_history, info)
        if self._plan is None:  # first step of the episode: nothing to overlap with
            self._plan, self._plan_start = self._infer(obs_history, info), self.t
            self.chunk_starts.append(self.t)
        if self._future is not None and self._future.done():
            fut, self._future = self._future, None
            self._adopt(fut.result(), self._submit_step)
        remaining = self._plan_start + len(self._plan) - self.t
        if remaining <= 0:
            self.stalls += 1
            if self._future is not None:
                fut, self._future = self._future, None
                adopted = self._adopt(fut.result(), self._submit_step)
            else:
                adopted = False
            if not adopted:
                self._plan, self._plan_start = self._infer(obs_history, info), self.t
                self.chunk_starts.append(self.t)
            remaining = self._plan_start + len(self._plan) - self.t
        if self._future is None and remaining <= self.lead:
            snapshot = {k: np.array(v, copy=True) for k, v in obs_history.items()}
            self._submit_step = self.t
            self._future = self._pool.submit(self._infer, snapshot, dict(info))
        action = self._plan[self.t - self._plan_start]
        self.t += 1
        return action[None].copy()

    def _join(self, chunk: np.ndarray, start: int) -> None:
        """A chunk computed from step ``start``'s observation joins the plan now (step t)."""
        plan = self._chunk_plan
        before = plan.n_chunks
        self.latencies.append(self.t - start)
        self.skipped += min(len(chunk), self.t - start)
        plan.add(chunk, start, self.t)
        if plan.n_chunks > before:
            self.chunk_starts.append(self.t)

    def _act_planned(self, obs_history, info) -> np.ndarray:
        """``act`` with an ``ensemble`` / ``blend`` :class:`~forcediff.handoff.ChunkPlan`."""
        plan = self._chunk_plan
        if plan.n_chunks == 0:  # first step of the episode: nothing to overlap with
            plan.wants_chunk(self.t, 0)
            self._join(self._infer(obs_history, info), self.t)
        if self._future is not None and self._future.done():
            fut, self._future = self._future, None
            self._join(fut.result(), self._submit_step)
        if plan.action(self.t) is None:
            self.stalls += 1
            if self._future is not None:
                fut, self._future = self._future, None
                self._join(fut.result(), self._submit_step)
            if plan.action(self.t) is None:
                self._join(self._infer(obs_history, info), self.t)
        if self._future is None and plan.wants_chunk(self.t, self.lead):
            snapshot = {k: np.array(v, copy=True) for k, v in obs_history.items()}
            self._submit_step = self.t
            self._future = self._pool.submit(self._infer, snapshot, dict(info))
        action = plan.action(self.t)
        self.t += 1
        return np.asarray(action, dtype=np.float32)[None].copy()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __del__(self):
        try:
            self._pool.shutdown(wait=False, cancel_futures=True)
        except Exception:  # noqa: BLE001
            pass


def expected_lead(latency_s: float, dt: float) -> int:
    """Lead (steps) that hides an inference latency of ``latency_s`` at control period ``dt``."""
    return max(1, math.ceil(latency_s / dt))
