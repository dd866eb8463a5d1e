"""Synthetic evaluation records with a known structure, for tests, demos and the notebook.

Not a simulator: a TCP that walks through the shelf, meets contacts at random and either
backs off (a reactive policy) or stalls against them with probability ``stall_prob``.
"""

from __future__ import annotations

import numpy as np

from forcediff.analysis.records import EpisodeRecord
from forcediff.safety import F_NET, F_PEAK
from forcediff.schema import CONTROL_HZ, make_action
from forcediff.task import eval_seed


def synthetic_episode(policy: str, index: int, n_steps: int = 120, stall_prob: float = 0.5,
                      outcome: str = "timeout", rng: np.random.Generator | None = None) -> EpisodeRecord:
    """One record of ``n_steps`` actions (``n_steps + 1`` observations).

    Contacts start at random steps and last 3 steps with forces above F_net or F_peak;
    the TCP stalls through the next 8 steps with probability ``stall_prob``, else it moves
    2 mm per step. Successful episodes get ``success_time`` = n_steps / f_s.
    """
    rng = rng or np.random.default_rng(index)
    T = n_steps + 1
    f_net = np.abs(rng.normal(2.0, 1.0, T))
    f_peak = np.abs(rng.normal(0.3, 0.15, T))
    speed = np.full(T, 0.002)
    for t0 in rng.choice(np.arange(5, max(6, T - 12)), size=max(1, T // 40), replace=False):
        if rng.random() < 0.5:
            f_net[t0:t0 + 3] = F_NET * rng.uniform(1.05, 1.6)
        else:
            f_peak[t0:t0 + 3] = F_PEAK * rng.uniform(1.05, 1.6)
        if rng.random() < stall_prob:
            speed[t0:t0 + 11] = 0.0
    pos = np.zeros((T, 3))
    pos[:, 0] = np.cumsum(np.r_[0.0, speed[:-1]])
    pos[:, 2] = 0.1
    action = np.stack([make_action(pos[t + 1], 0.0, False) for t in range(n_steps)])
    return EpisodeRecord(policy=policy, seed=eval_seed(index), index=index, outcome=outcome,
                         success_time=n_steps / CONTROL_HZ if outcome == "success" else None,
                         n_steps=n_steps, f_net=f_net, f_peak=f_peak, tcp_pos=pos, action=action)


def synthetic_records(policy: str, n: int = 6, p_success: float = 0.5, p_excessive: float = 0.1,
                      stall_prob: float = 0.5, n_steps: int = 120, seed: int = 0) -> list[EpisodeRecord]:
    """``n`` synthetic records of one policy; outcomes drawn with the given probabilities."""
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(n):
        u = rng.random()
        outcome = "success" if u < p_success else ("excessive_force" if u < p_success + p_excessive
                                                   else "timeout")
        steps = int(rng.integers(n_steps // 2, n_steps + 1))
        recs.append(synthetic_episode(policy, i, steps, stall_prob, outcome, rng))
    return recs
