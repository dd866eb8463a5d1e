"""Chunk hand-off: how the actions of successive action chunks join.

A policy predicts a chunk of k actions (k, 8) from the observation of step s, action i meant
for step s + i. ``execution.handoff`` chooses how the chunks are executed:

``none``
    Execute a chunk whole, then replan (the paper's behaviour: k = n_act = 8 actions per
    inference). The commanded trajectory can jump where one chunk ends and the next begins.
``ensemble``
    Temporal ensembling (ACT, Zhao et al. 2023): replan every ``ensemble_every`` steps and
    execute at step t the weighted average of every stored chunk's action for t, weight
    exp(-m·i) for the i-th oldest prediction (i = 0 the oldest), m = ``ensemble_decay``
    (dimensionless, per prediction; ACT's m = 0.01 weighs the predictions almost equally, a
    larger m favours the older ones). Costs k / ``ensemble_every`` inferences per k steps.
``blend``
    Overlapped inference with a cross-fade: the next chunk is requested while the current one
    still has ``blend_steps`` = B actions left; over those B steps the executed action is
    (1 - α_j)·old + α_j·new with α_j = (j + 1) / (B + 1), j = 0 .. B - 1 (linear, so each step
    moves 1 / (B + 1) of the way from the old plan to the new one), then the new chunk runs
    alone. Costs k / (k - B) inferences per k steps.

Averages and cross-fades act on the position and the suction value linearly and on the
quaternion as a normalised weighted sum (signs aligned first, canonical hemisphere after).

:class:`ChunkPlan` (``ensemble``, ``blend``) holds the actions planned for the steps ahead;
the simulator's rollout loop (:func:`forcediff.rollout.episode_loop`) and the robot's
overlapped agent (:class:`forcediff.hardware.async_agent.AsyncChunkAgent`) drive the same
plans. :func:`chunk_jumps` measures the discontinuity of any executed action sequence.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from forcediff.schema import ACTION_GRIPPER, ACTION_POS, ACTION_QUAT, canonicalize_quat

HANDOFF_MODES: tuple[str, ...] = ("none", "ensemble", "blend")
ENSEMBLE_EVERY: int = 1
"""Replanning period of temporal ensembling, control steps."""
ENSEMBLE_DECAY: float = 0.01
"""m of the ensembling weights exp(-m·i), i the age rank of a prediction (0 = oldest); ACT's value."""
BLEND_STEPS: int = 4
"""Length of the cross-fade of ``blend``, control steps (half the 8-action chunk: 2x inferences)."""


@dataclass
class ExecutionConfig:
    """The ``execution`` block: ``handoff`` and its constants (see the module docstring)."""

    handoff: str = "none"
    ensemble_every: int = ENSEMBLE_EVERY
    ensemble_decay: float = ENSEMBLE_DECAY
    blend_steps: int = BLEND_STEPS

    def __post_init__(self):
        if self.handoff not in HANDOFF_MODES:
            raise ValueError(f"execution.handoff={self.handoff!r} is not one of {list(HANDOFF_MODES)}")
        if int(self.ensemble_every) < 1 or int(self.blend_steps) < 1:
            raise ValueError(f"ensemble_every and blend_steps must be >= 1, got {self.ensemble_every}, "
                             f"{self.blend_steps}")
        if not (math.isfinite(self.ensemble_decay) and self.ensemble_decay >= 0):
            raise ValueError(f"ensemble_decay must be finite and >= 0, got {self.ensemble_decay}")

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "ExecutionConfig":
        """An ``execution`` block (``{handoff, ensemble_every, ensemble_decay, blend_steps}``;
        missing or null keys take the defaults) -> a ExecutionConfig."""
        d = {k: v for k, v in dict(cfg or {}).items() if v is not None}
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown execution setting(s) {sorted(unknown)}; known: "
                             f"{sorted(cls.__dataclass_fields__)}")
        kinds = {"handoff": str, "ensemble_every": int, "ensemble_decay": float, "blend_steps": int}
        return cls(**{k: kinds[k](v) for k, v in d.items()})

    def as_dict(self) -> dict:
        return asdict(self)

    def plan(self) -> "ChunkPlan":
        """A fresh plan of this mode (``none`` has none: the loops keep their whole-chunk path)."""
        if self.handoff == "ensemble":
            return EnsemblePlan(self.ensemble_every, self.ensemble_decay)
        if self.handoff == "blend":
            return BlendPlan(self.blend_steps)
        raise ValueError("handoff 'none' executes whole chunks and uses no ChunkPlan")


def mix_actions(actions, weights) -> np.ndarray:
    """The weighted combination (8,) of actions (n, 8): position and suction value as the
    weighted mean, the quaternion as the normalised weighted sum of sign-aligned quaternions."""
    a = np.asarray(actions, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    out = np.empty(a.shape[1])
    out[ACTION_POS] = w @ a[:, ACTION_POS]
    out[ACTION_GRIPPER] = w @ a[:, ACTION_GRIPPER]
    q = a[:, ACTION_QUAT]
    q = np.where((q @ q[0] < 0)[:, None], -q, q)
    s = w @ q
    out[ACTION_QUAT] = canonicalize_quat(s / np.linalg.norm(s))
    return out.astype(np.float32)


class ChunkPlan:
    """Actions planned for the steps ahead, built from chunks as they arrive.

    ``add(chunk, start, t)``: a chunk (k, 8) whose first action is for step ``start`` arrives
    at step ``t`` ≥ ``start`` (its actions for steps before t are past). ``action(t)``: the
    action (8,) for step t, None when no chunk covers t. ``wants_chunk(t, lead)``: whether a
    chunk requested at step t (arriving ``lead`` steps later) is due. ``n_chunks``: chunks added.
    """

    def __init__(self):
        self.n_chunks = 0

    def add(self, chunk, start: int, t: int) -> None:
        raise NotImplementedError

    def action(self, t: int) -> np.ndarray | None:
        raise NotImplementedError

    def remaining(self, t: int) -> int:
        """Steps from t on that the plan still covers."""
        raise NotImplementedError

    def wants_chunk(self, t: int, lead: int = 0) -> bool:
        raise NotImplementedError


class EnsemblePlan(ChunkPlan):
    """Temporal ensembling: every stored chunk's action for step t, weighted exp(-m·i)."""

    def __init__(self, every: int = ENSEMBLE_EVERY, decay: float = ENSEMBLE_DECAY):
        super().__init__()
        self.every, self.decay = int(every), float(decay)
        self._chunks: list[tuple[int, np.ndarray]] = []
        self._last_request: int | None = None

    def add(self, chunk, start: int, t: int) -> None:
        self._chunks.append((int(start), np.asarray(chunk, dtype=np.float32)))
        self._chunks.sort(key=lambda sc: sc[0])
        self.n_chunks += 1

    def covering(self, t: int) -> list[np.ndarray]:
        """The stored chunks' actions for step t, oldest prediction first (drops spent chunks)."""
        self._chunks = [(s, c) for s, c in self._chunks if s + len(c) > t]
        return [c[t - s] for s, c in self._chunks if s <= t]

    def action(self, t: int) -> np.ndarray | None:
        acts = self.covering(t)
        if not acts:
            return None
        return mix_actions(acts, np.exp(-self.decay * np.arange(len(acts))))

    def remaining(self, t: int) -> int:
        return max((s + len(c) - t for s, c in self._chunks), default=0)

    def wants_chunk(self, t: int, lead: int = 0) -> bool:
        due = (self._last_request is None or t - self._last_request >= self.every
               or self.remaining(t) <= lead)
        if due:
            self._last_request = t
        return due


class BlendPlan(ChunkPlan):
    """Overlapped inference: a new chunk is cross-faded into the old plan's remaining actions."""

    def __init__(self, steps: int = BLEND_STEPS):
        super().__init__()
        self.steps = int(steps)
        self._plan: np.ndarray | None = None
        self._start = 0

    def add(self, chunk, start: int, t: int) -> None:
        new = np.asarray(chunk, dtype=np.float32)[max(0, t - int(start)):]
        if not len(new):
            return   # arrived after its last step
        self.n_chunks += 1
        old = self._plan[t - self._start:] if self._plan is not None and t >= self._start else new[:0]
        n = min(self.steps, len(old), len(new))
        fade = new.copy()
        for j in range(n):
            alpha = (j + 1) / (n + 1)
            fade[j] = mix_actions(np.stack([old[j], new[j]]), [1.0 - alpha, alpha])
        self._plan, self._start = fade, int(t)

    def action(self, t: int) -> np.ndarray | None:
        if self._plan is None or not 0 <= t - self._start < len(self._plan):
            return None
        return self._plan[t - self._start]

    def remaining(self, t: int) -> int:
        return 0 if self._plan is None else max(0, self._start + len(self._plan) - t)

    def wants_chunk(self, t: int, lead: int = 0) -> bool:
        return self._plan is None or self.remaining(t) <= self.steps + lead


def chunk_jumps(actions, chunk_start) -> dict[str, float]:
    """Discontinuity of an executed action sequence at chunk boundaries.

    The commanded TCP step is s_t = pos_t - pos_(t-1) (m per control step, the commanded
    velocity times 0.1 s); its jump at step t ≥ 2 is ‖s_t - s_(t-1)‖, in mm.

    Args:
        actions: (T, 8) executed actions.
        chunk_start: (T,) bool, True where a newly arrived chunk began to act.

    Returns:
        ``boundary_jump_mm`` (mean jump at chunk starts), ``within_jump_mm`` (mean at the
        other steps), ``max_jump_mm`` (over all steps); NaN where there is no such step.
    """
    pos = np.asarray(actions, dtype=np.float64).reshape(-1, 8)[:, ACTION_POS]
    starts = np.asarray(chunk_start, dtype=bool).reshape(-1)
    if len(starts) != len(pos):
        raise ValueError(f"{len(starts)} chunk_start flags for {len(pos)} actions")
    jump = np.linalg.norm(np.diff(pos, n=2, axis=0), axis=1) * 1000.0   # steps t = 2 .. T-1
    at = starts[2:]

    def mean(x) -> float:
        return float(np.mean(x)) if len(x) else float("nan")

    return {"boundary_jump_mm": mean(jump[at]), "within_jump_mm": mean(jump[~at]),
            "max_jump_mm": float(jump.max()) if len(jump) else float("nan")}
