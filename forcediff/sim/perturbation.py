"""Perturbed execution of demonstrations (noise injection in the spirit of DART, Laskey et
al. 2017, "DART: Noise Injection for Robust Imitation Learning").

A scripted expert that always executes its own plan only visits states on its own path, so a
cloned policy never sees what to do a few millimetres off it. :class:`PerturbedExecution` wraps
the environment a demonstration is collected in: with probability ``p_chunk`` an action chunk
is *executed* with a horizontal position offset that ramps linearly from 0 to a random vector
over the chunk, while the episode *records* the expert's unperturbed command (the rollout
stores the action it was handed, not what the wrapper sends on). The expert replans every
chunk from the state it finds, so the recorded labels show how it steers back: toward its path,
and with a command close to the TCP when a push meets resistance.

Only collection uses the wrapper; the task's environment, in which policies are trained for and
evaluated, is unchanged. The expert plans with ``env.unwrapped`` (the plain simulator), so its
lookahead never sees the offsets.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from forcediff.schema import ACTION_POS, N_ACTION_STEPS

PERTURBATION_SALT: int = 0x5EED_DA27
"""Mixed into the scene seed for the offsets' generator, so that they differ from every other
random stream seeded by the scene."""


@dataclass(frozen=True)
class Perturbation:
    """Settings of :class:`PerturbedExecution` (all lengths in m)."""

    p_chunk: float = 0.3
    """Probability that a chunk is executed with an offset."""
    sigma: float = 0.006
    """Standard deviation of each horizontal offset component (x, y), m."""
    max_offset: float = 0.012
    """The offset's norm is clipped to this, m."""
    chunk: int = N_ACTION_STEPS
    """Actions per chunk; offsets start at multiples of it (the expert's chunks)."""

    def __post_init__(self):
        if not 0.0 <= self.p_chunk <= 1.0:
            raise ValueError(f"perturbation p_chunk must be in [0, 1], got {self.p_chunk}")
        if not (math.isfinite(self.sigma) and self.sigma >= 0.0):
            raise ValueError(f"perturbation sigma must be a finite length >= 0 (m), got {self.sigma}")
        if not (math.isfinite(self.max_offset) and self.max_offset >= 0.0):
            raise ValueError(f"perturbation max_offset must be a finite length >= 0 (m), "
                             f"got {self.max_offset}")
        if int(self.chunk) != self.chunk or self.chunk < 1:
            raise ValueError(f"perturbation chunk must be an integer >= 1, got {self.chunk}")

    @classmethod
    def from_mapping(cls, value: Mapping[str, Any] | None) -> "Perturbation | None":
        """``None`` -> None; a mapping (a Hydra block) -> the settings, refusing unknown keys."""
        if value is None:
            return None
        unknown = sorted(set(value) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"perturbation: unknown field(s) {unknown}; "
                             f"valid: {sorted(cls.__dataclass_fields__)}")
        return cls(**dict(value))


def offset_ramp(offset: np.ndarray, chunk: int) -> np.ndarray:
    """The per-step offsets (chunk, 2) of one perturbed chunk: ``offset * (k + 1) / chunk`` for
    step k, so the executed command moves away from the expert's gradually and reaches the full
    ``offset`` (m) at the chunk's last step."""
    k = np.arange(1, chunk + 1, dtype=np.float64)[:, None] / chunk
    return k * np.asarray(offset, dtype=np.float64)[None, :2]


def sample_offset(rng: np.random.Generator, cfg: Perturbation) -> np.ndarray:
    """One chunk's horizontal offset (2,), m: zeros with probability ``1 - p_chunk``, else
    N(0, sigma^2) per axis with its norm clipped to ``max_offset``."""
    if rng.random() >= cfg.p_chunk:
        return np.zeros(2)
    d = rng.normal(0.0, cfg.sigma, size=2)
    n = float(np.linalg.norm(d))
    return d * (cfg.max_offset / n) if n > cfg.max_offset else d


class PerturbedExecution:
    """Execute actions with chunk-wise horizontal offsets (see the module docstring). Any
    gymnasium-style env (``reset``/``step``) can be wrapped; other attributes are the env's.

    Args:
        env: the environment (Hydra instantiates a nested ``env`` spec first).
        p_chunk, sigma, max_offset, chunk: :class:`Perturbation` fields.

    The offsets of an episode depend only on its reset seed (and :data:`PERTURBATION_SALT`).
    ``executed_offsets`` holds the (2,) offset of every chunk of the current episode, m.
    """

    def __init__(self, env, p_chunk: float = Perturbation.p_chunk,
                 sigma: float = Perturbation.sigma, max_offset: float = Perturbation.max_offset,
                 chunk: int = Perturbation.chunk):
        self.env = env
        self.perturbation = Perturbation(float(p_chunk), float(sigma), float(max_offset), int(chunk))
        self._rng = np.random.default_rng(PERTURBATION_SALT)
        self._t = 0
        self._ramp = np.zeros((self.perturbation.chunk, 2))
        self.executed_offsets: list[np.ndarray] = []

    @property
    def unwrapped(self):
        """The plain environment (what the expert plans with)."""
        return getattr(self.env, "unwrapped", self.env)

    def __getattr__(self, name: str):
        if name == "env":  # not yet set (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._rng = np.random.default_rng(None if seed is None else [int(seed), PERTURBATION_SALT])
        self._t = 0
        self.executed_offsets = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        cfg = self.perturbation
        k = self._t % cfg.chunk
        if k == 0:
            offset = sample_offset(self._rng, cfg)
            self.executed_offsets.append(offset)
            self._ramp = offset_ramp(offset, cfg.chunk)
        executed = np.array(action, dtype=np.float64, copy=True)
        executed[ACTION_POS][:2] += self._ramp[k]
        self._t += 1
        return self.env.step(executed.astype(np.asarray(action).dtype, copy=False))

    def close(self) -> None:
        self.env.close()


def perturbed_env_spec(env_spec: Mapping[str, Any], perturbation: Mapping[str, Any] | None) -> dict:
    """The Hydra spec of ``env_spec`` wrapped in :class:`PerturbedExecution` with
    ``perturbation``'s settings (validated); ``env_spec`` itself when ``perturbation`` is None."""
    cfg = Perturbation.from_mapping(perturbation)
    if cfg is None:
        return dict(env_spec)
    return {"_target_": f"{__name__}.PerturbedExecution", "env": dict(env_spec), **asdict(cfg)}
