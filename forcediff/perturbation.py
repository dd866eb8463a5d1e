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

A second, optional perturbation acts where the task ends. A cloned policy that carries the
target out of the shelf may keep pulling past home, into states no demonstration visits. With
probability ``p_overshoot`` an episode's carry to home overshoots: its first chunk that starts
with the target held, the TCP within :data:`OVERSHOOT_ZONE` in front of home (along x) and not
yet at home is executed with an extra offset along −x (towards the workspace edge) of
``overshoot_min`` .. ``overshoot_max``, so the TCP passes home at the carrying speed while the
expert's recorded commands lead back to it. At most one chunk per episode is offset this way,
and never one that starts at home (the expert's dwell and release), so the release still
happens at home.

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
from forcediff.task import HOME_POSE, at_home

PERTURBATION_SALT: int = 0x5EED_DA27
"""Mixed into the scene seed for the offsets' generator, so that they differ from every other
random stream seeded by the scene."""
OVERSHOOT_ZONE: float = 0.06
"""The overshoot offset applies to a chunk that starts less than this (m) in front of home along
x: the expert reaches home within that chunk (at its 7.5 mm per step), so the offset carries the
TCP past home."""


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
    p_overshoot: float = 0.0
    """Probability that an episode's first chunk of the carry's last stretch to home (target
    held, :func:`carrying_to_home`) is executed with an extra offset along −x (see the module
    docstring)."""
    overshoot_min: float = 0.03
    """Smallest extra −x offset of an overshoot chunk, m."""
    overshoot_max: float = 0.08
    """Largest extra −x offset of an overshoot chunk, m (drawn uniformly in between)."""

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
        if not 0.0 <= self.p_overshoot <= 1.0:
            raise ValueError(f"perturbation p_overshoot must be in [0, 1], got {self.p_overshoot}")
        if not (math.isfinite(self.overshoot_min) and math.isfinite(self.overshoot_max)
                and 0.0 <= self.overshoot_min <= self.overshoot_max):
            raise ValueError(f"perturbation overshoot_min, overshoot_max must be finite lengths with "
                             f"0 <= min <= max (m), got {self.overshoot_min}, {self.overshoot_max}")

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


def carrying_to_home(tcp_pose, target_held: bool) -> bool:
    """Whether a chunk starting at ``tcp_pose`` (7,) is on the carry's last stretch to home: the
    target is held, the TCP is less than :data:`OVERSHOOT_ZONE` in front of home along x (or
    beyond it) and not at home (:func:`at_home`)."""
    return bool(target_held and float(tcp_pose[0]) < HOME_POSE[0] + OVERSHOOT_ZONE
                and not at_home(tcp_pose))


def sample_overshoot(rng: np.random.Generator, cfg: Perturbation) -> np.ndarray:
    """The extra offset (2,) of an episode's first carry-to-home chunk, m: zeros with probability
    ``1 - p_overshoot``, else (−U(overshoot_min, overshoot_max), 0)."""
    if rng.random() >= cfg.p_overshoot:
        return np.zeros(2)
    return np.array([-rng.uniform(cfg.overshoot_min, cfg.overshoot_max), 0.0])


class PerturbedExecution:
    """Execute actions with chunk-wise horizontal offsets (see the module docstring). Any
    gymnasium-style env (``reset``/``step``) can be wrapped; other attributes are the env's.

    Args:
        env: the environment (Hydra instantiates a nested ``env`` spec first).
        p_chunk, sigma, max_offset, chunk, p_overshoot, overshoot_min, overshoot_max:
            :class:`Perturbation` fields. With ``p_overshoot > 0`` the env must offer
            ``privileged()["target_held"]`` (the simulator does).

    The offsets of an episode depend only on its reset seed (and :data:`PERTURBATION_SALT`);
    with ``p_overshoot = 0`` they are those of the sideways perturbation alone.
    ``executed_offsets`` holds the (2,) offset of every chunk of the current episode, m, and
    ``overshoot_chunk`` the index of the chunk offset along −x (None if none was).
    """

    def __init__(self, env, p_chunk: float = Perturbation.p_chunk,
                 sigma: float = Perturbation.sigma, max_offset: float = Perturbation.max_offset,
                 chunk: int = Perturbation.chunk, p_overshoot: float = Perturbation.p_overshoot,
                 overshoot_min: float = Perturbation.overshoot_min,
                 overshoot_max: float = Perturbation.overshoot_max):
        self.env = env
        self.perturbation = Perturbation(float(p_chunk), float(sigma), float(max_offset), int(chunk),
                                         float(p_overshoot), float(overshoot_min), float(overshoot_max))
        self._rng = np.random.default_rng(PERTURBATION_SALT)
        self._t = 0
        self._tcp = None
        self._ramp = np.zeros((self.perturbation.chunk, 2))
        self.executed_offsets: list[np.ndarray] = []
        self.overshoot_chunk: int | None = None
        self._carry_seen = False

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
        self.overshoot_chunk = None
        self._carry_seen = False
        obs, info = self.env.reset(seed=seed, options=options)
        self._tcp = obs["tcp_pose"]
        return obs, info

    def _chunk_offset(self) -> np.ndarray:
        cfg = self.perturbation
        offset = sample_offset(self._rng, cfg)
        if (cfg.p_overshoot > 0.0 and not self._carry_seen
                and carrying_to_home(self._tcp, self.unwrapped.privileged()["target_held"])):
            self._carry_seen = True
            extra = sample_overshoot(self._rng, cfg)
            if np.any(extra):
                self.overshoot_chunk = len(self.executed_offsets)
                offset = offset + extra
        return offset

    def step(self, action):
        cfg = self.perturbation
        k = self._t % cfg.chunk
        if k == 0:
            offset = self._chunk_offset()
            self.executed_offsets.append(offset)
            self._ramp = offset_ramp(offset, cfg.chunk)
        executed = np.array(action, dtype=np.float64, copy=True)
        executed[ACTION_POS][:2] += self._ramp[k]
        self._t += 1
        out = self.env.step(executed.astype(np.asarray(action).dtype, copy=False))
        self._tcp = out[0]["tcp_pose"]
        return out

    def close(self) -> None:
        self.env.close()


def perturbed_env_spec(env_spec: Mapping[str, Any], perturbation: Mapping[str, Any] | None) -> dict:
    """The Hydra spec of ``env_spec`` wrapped in :class:`PerturbedExecution` with
    ``perturbation``'s settings (validated); ``env_spec`` itself when ``perturbation`` is None."""
    cfg = Perturbation.from_mapping(perturbation)
    if cfg is None:
        return dict(env_spec)
    return {"_target_": f"{__name__}.PerturbedExecution", "env": dict(env_spec), **asdict(cfg)}
