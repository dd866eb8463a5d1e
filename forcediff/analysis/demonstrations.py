"""The demonstrations' own force behaviour: do the expert's episodes contain force events a
force-informed policy could learn to react to?

Force inputs can only help if the demonstrations show force-dependent behaviour. This module
reads the recorded observations of the training demonstrations from the replay buffer —
``wrench`` (T, 6) measured wrench (N, N·m) and ``tactile`` (T, 2, 49, 3) measured taxel forces
(N), turned into the same per-step ``f_net`` / ``f_peak`` traces the evaluation records hold
(:func:`forcediff.safety.net_force`, :func:`forcediff.safety.peak_taxel_force`), and
``tcp_pose`` (T, 7) → ``tcp_pos`` (T, 3) m — and counts, with the evaluation's definitions
(:mod:`forcediff.analysis.reactions`), the steps over each force threshold and the failed
reactions. The force–motion heatmap of these samples is drawn with
:func:`forcediff.analysis.heatmaps.plot_force_motion`, beside the policies'.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from forcediff.analysis.reactions import displacement_next, failed_reactions
from forcediff.safety import F_NET, F_PEAK, net_force, peak_taxel_force
from forcediff.schema import POSE_POS

DEMO_KEYS: tuple[str, ...] = ("wrench", "tactile", "tcp_pose")
"""Replay-buffer keys the force traces are made from."""
DEMONSTRATIONS: str = "demonstrations"
"""Name of the demonstrations' row in heatmaps and failed-reaction tables."""


def demonstration_traces(buffer, episodes) -> list[dict[str, np.ndarray]]:
    """Per-step force and position traces of ``episodes`` of a replay buffer.

    Args:
        buffer: a :class:`forcediff.data.replay_buffer.ReplayBuffer` holding ``wrench``,
            ``tactile`` and ``tcp_pose``.
        episodes: episode indices (the training demonstrations).

    Returns:
        One dict per episode: ``f_net`` (T,) N, ``f_peak`` (T,) N, ``tcp_pos`` (T, 3) m.
    """
    missing = [k for k in DEMO_KEYS if k not in buffer.keys]
    if missing:
        raise KeyError(
            f"replay buffer {buffer.path} lacks {missing}; the demonstrations' force "
            f"statistics need {list(DEMO_KEYS)}"
        )
    out = []
    for i in episodes:
        ep = buffer.get_episode(int(i), keys=DEMO_KEYS)
        out.append(
            {
                "f_net": net_force(ep["wrench"]),
                "f_peak": peak_taxel_force(ep["tactile"]),
                "tcp_pos": np.asarray(ep["tcp_pose"], dtype=np.float64)[:, POSE_POS],
            }
        )
    return out


@dataclass(frozen=True)
class DemonstrationStats:
    """Force statistics of a set of demonstrations (counts are timesteps unless named).

    ``over_net`` / ``over_peak``: judged steps (a full 0.8 s future) with the measured net /
    peak taxel force above F_net / F_peak; ``reacted``: of the steps over either threshold,
    those followed by ≥ 0.5 cm TCP motion within 0.8 s; ``failed_reactions``: the others
    (the evaluation's count, also split by force); ``episodes_with_force_event``: episodes
    with at least one step over a threshold; ``max_f_net`` / ``max_f_peak`` in N.
    """

    n_episodes: int
    steps: int
    judged_steps: int
    over_net: int
    over_peak: int
    reacted: int
    failed_reactions: int
    failed_reactions_net: int
    failed_reactions_peak: int
    episodes_with_force_event: int
    max_f_net: float
    max_f_peak: float
    median_episode_max_f_net: float

    def to_dict(self) -> dict:
        return asdict(self)


def demonstration_stats(traces) -> DemonstrationStats:
    """Count force events and failed reactions over the traces of :func:`demonstration_traces`."""
    traces = list(traces)
    if not traces:
        raise ValueError("no demonstrations to summarise")
    steps = judged = over_net = over_peak = reacted = events = 0
    fr = fr_net = fr_peak = 0
    ep_max = []
    for t in traces:
        rep = failed_reactions(t["f_net"], t["f_peak"], t["tcp_pos"])
        judged_mask = np.isfinite(displacement_next(t["tcp_pos"]))
        over = judged_mask & ((t["f_net"] > F_NET) | (t["f_peak"] > F_PEAK))
        steps += len(t["f_net"])
        judged += rep.judged
        over_net += int(np.sum(judged_mask & (t["f_net"] > F_NET)))
        over_peak += int(np.sum(judged_mask & (t["f_peak"] > F_PEAK)))
        reacted += int(np.sum(over & ~rep.mask))
        events += bool(np.any((t["f_net"] > F_NET) | (t["f_peak"] > F_PEAK)))
        fr, fr_net, fr_peak = fr + rep.count, fr_net + rep.net, fr_peak + rep.peak
        ep_max.append(float(np.max(t["f_net"])) if len(t["f_net"]) else 0.0)
    return DemonstrationStats(
        n_episodes=len(traces),
        steps=steps,
        judged_steps=judged,
        over_net=over_net,
        over_peak=over_peak,
        reacted=reacted,
        failed_reactions=fr,
        failed_reactions_net=fr_net,
        failed_reactions_peak=fr_peak,
        episodes_with_force_event=events,
        max_f_net=float(max(float(np.max(t["f_net"])) for t in traces if len(t["f_net"]))),
        max_f_peak=float(max(float(np.max(t["f_peak"])) for t in traces if len(t["f_peak"]))),
        median_episode_max_f_net=float(np.median(ep_max)),
    )


def counted(n: int, singular: str, plural: str) -> str:
    """``n`` with the noun phrase in the number it takes: ``counted(1, "was", "were")``."""
    return f"{n} {singular if n == 1 else plural}"


def implication(stats: DemonstrationStats) -> str:
    """One sentence on what the demonstrations' force events imply for the modality comparison,
    from the numbers only (the thresholds: fewer than 1 in 1000 judged steps over a limit is
    "almost never")."""
    over = stats.over_net + stats.over_peak
    frac = over / max(1, stats.judged_steps)
    where = (
        f"{stats.episodes_with_force_event} of {stats.n_episodes} demonstrations reach a force "
        f"limit ({over} of {stats.judged_steps} judged steps, {100 * frac:.2f} %; "
        f"{stats.reacted} followed by a reaction, "
        f"{counted(stats.failed_reactions, 'failed reaction', 'failed reactions')})"
    )
    if over == 0:
        return (
            f"No demonstration step exceeds F_net = {F_NET:g} N or F_peak = {F_PEAK:g} N: the "
            "expert never shows a reaction to a force limit, so a force-informed policy has no "
            "force-dependent behaviour to imitate, and any difference between the four policies "
            "comes from the force signal as a state cue, not from learnt reactions."
        )
    if frac < 1e-3:
        return (
            f"Force events are rare: {where}. The force inputs carry little behaviour to imitate; "
            "expect at most small differences between the four policies from reactions."
        )
    return (
        f"The demonstrations contain force-dependent behaviour: {where}. Force inputs can "
        "inform the policy where the expert met and answered a limit."
    )
