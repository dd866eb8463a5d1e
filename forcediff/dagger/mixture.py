"""DAgger's rollout agent: executes a β-mixture of policy and operator chunks and records the
operator's chunk for every observation history it is shown, as the label.

The operator (:class:`~forcediff.operator.agent.OperatorAgent`) decides from the observation
history alone, so labelling a visited state costs exactly one operator decision: nothing is
simulated ahead, no environment is read. It is asked at every request of the rollout loop,
whoever acts; the mixture therefore hands the loop chunks of the operator's length
(:data:`~forcediff.operator.agent.CHUNK` = 4 actions) and a policy chunk (8 actions) is
executed in two such pieces, unchanged: the executed actions and the physics are those of a
plain policy rollout, while the operator labels every 0.4 s, its own rate.

Who acts is drawn per chunk (a policy chunk or an operator chunk), from a generator seeded with
``(seed, scene seed)``: with probability β the operator's chunk, else the policy's. β = 1 is a
plain operator episode (the policy is never asked); β = 0 a plain policy episode, labelled.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from forcediff.schema import ACTION_DIM

MIXTURE_VERSION = "1"


def _tail(obs_history: Mapping[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The last ``n`` frames of every key: (n, *shape)."""
    return {k: np.asarray(v)[-n:] for k, v in obs_history.items()}


class MixtureAgent:
    """The rollout :class:`~forcediff.rollout.Agent` of one DAgger episode.

    Args:
        policy: an agent with ``act`` / ``reset`` / ``n_obs_steps`` (the trained policy,
            :class:`~forcediff.agents.PolicyAgent`); may be None only with ``beta`` = 1.
        operator: the labeller (``act`` from observations only, ``reset``, ``n_obs_steps``).
        beta: probability in [0, 1] that a chunk is the operator's.
        seed: base seed of the per-chunk draws (episode ``s`` draws from ``(seed, s)``).

    After an episode: ``labels`` (T', 8) float32, the operator's action for every executed
    step (T' ≥ the episode's T; the last chunk may be cut by the episode's end) and
    ``by_operator`` (T',) bool, True where the executed action was the operator's.
    """

    name = "dagger_mixture"
    version = MIXTURE_VERSION

    def __init__(self, policy, operator, beta: float, seed: int = 0):
        if not 0.0 <= float(beta) <= 1.0:
            raise ValueError(f"dagger beta must be in [0, 1], got {beta}")
        if policy is None and float(beta) < 1.0:
            raise ValueError(f"dagger beta={beta} < 1 needs a policy to mix in")
        self.policy, self.operator = policy, operator
        self.beta, self.seed = float(beta), int(seed)
        self.n_obs_steps = max(int(operator.n_obs_steps), int(getattr(policy, "n_obs_steps", 1)))
        self.reset(None)

    def reset(self, seed: int | None) -> None:
        """A new episode on scene ``seed``: operator, policy and the draws restart."""
        self.operator.reset(seed)
        if self.policy is not None:
            self.policy.reset(seed)
        self._rng = np.random.default_rng([self.seed, int(seed or 0)])
        self._pending = np.zeros((0, ACTION_DIM), np.float32)   # rest of the acting policy chunk
        self._labels: list[np.ndarray] = []
        self._by_operator: list[np.ndarray] = []

    @property
    def labels(self) -> np.ndarray:
        return (np.concatenate(self._labels).astype(np.float32) if self._labels
                else np.zeros((0, ACTION_DIM), np.float32))

    @property
    def by_operator(self) -> np.ndarray:
        return np.concatenate(self._by_operator) if self._by_operator else np.zeros(0, bool)

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        """The operator labels this history; the chunk executed is its own chunk or the next
        piece (operator-chunk length) of the acting policy chunk."""
        label = np.asarray(self.operator.act(_tail(obs_history, self.operator.n_obs_steps), info),
                           dtype=np.float32).reshape(-1, ACTION_DIM)
        k = len(label)
        if not len(self._pending) and self._rng.random() < self.beta:
            executed, mine = label, True
        else:
            if not len(self._pending):
                chunk = np.asarray(self.policy.act(_tail(obs_history, self.policy.n_obs_steps), info),
                                   dtype=np.float32).reshape(-1, ACTION_DIM)
                if len(chunk) % k:
                    raise ValueError(f"the policy's chunk of {len(chunk)} actions is not a multiple of "
                                     f"the operator's {k}: the operator could not label every step")
                self._pending = chunk
            executed, self._pending, mine = self._pending[:k], self._pending[k:], False
        self._labels.append(label)
        self._by_operator.append(np.full(k, mine))
        return executed


def labelled_episode(result, agent: MixtureAgent) -> dict[str, np.ndarray]:
    """The recorded episode of ``result`` (an :class:`~forcediff.rollout.EpisodeResult`) with
    its actions replaced by ``agent``'s labels: obs[t] and the operator's action for it."""
    from forcediff.schema import ACTION_KEY

    if result.episode is None:
        raise ValueError("the DAgger rollout must be recorded (record=True)")
    labels = agent.labels
    t = result.n_steps
    if len(labels) < t:
        raise RuntimeError(f"{len(labels)} operator labels for an episode of {t} steps")
    executed = np.asarray(result.traces["action"], np.float32)
    mine = agent.by_operator[:t]
    if not np.array_equal(executed[mine], labels[:t][mine]):
        raise RuntimeError("executed operator actions differ from its labels: the rollout loop "
                           "did not execute the mixture's chunks whole (guard or hand-off on?)")
    return {**result.episode, ACTION_KEY: labels[:t].copy()}
