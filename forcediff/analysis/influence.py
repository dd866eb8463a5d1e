"""Modality influence: does a trained policy actually use each of its inputs?

For a set of real observation windows (B, n_obs_steps, ...) the policy's predicted action
chunks are compared with the chunks it predicts when one modality is replaced

- ``mean``: by its mean over the observation set (a "typical" value, no information), or
- ``shuffle``: by the same modality of another, randomly paired real observation (another
  timestep's value: realistic, but unrelated to the rest of the observation).

The diffusion sampler is stochastic, so every comparison reuses the same sampling noise
(the same seeded ``torch.Generator`` per batch), and the change caused by a *different* noise
draw alone is reported as the ``noise`` floor: an input matters when its change clearly
exceeds that floor. Inputs the policy masks (e.g. wrench and tactile for ``baseline``) give
exactly zero. Users of Diffusion Policy found that zeroing force inputs changed nothing
(its issue #156); this measures it.

Metrics per (modality, mode), averaged over windows and the chunk's steps:
``pos_mm`` mean ‖Δ position‖ in mm, ``yaw_deg`` mean |Δ yaw| in degrees, ``grip`` mean
|Δ suction command|, ``ratio`` = pos_mm / noise pos_mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from forcediff.analysis.figures import save_figure
from forcediff.schema import (
    ACTION_GRIPPER,
    ACTION_POS,
    ACTION_QUAT,
    N_OBS_STEPS,
    OBS_KEYS,
    POSE_QUAT,
    quat_to_yaw,
)

MODALITIES: tuple[str, ...] = OBS_KEYS
"""camera, tactile, wrench, tcp_pose, pressure."""
MODES: tuple[str, ...] = ("mean", "shuffle")
METRICS: tuple[str, ...] = ("pos_mm", "yaw_deg", "grip")


@dataclass
class InfluenceReport:
    """Influence of each modality on one policy's actions.

    ``effects[modality][mode]`` and ``noise`` are dicts of :data:`METRICS` (+ ``ratio``);
    ``masked`` lists the modalities the policy zero-masks; ``n`` windows were used.
    """

    policy: str
    n: int
    noise: dict
    effects: dict = field(default_factory=dict)
    masked: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"policy": self.policy, "n": self.n, "noise": self.noise, "effects": self.effects,
                "masked": self.masked}


def observation_windows(episodes, n: int, n_obs_steps: int = N_OBS_STEPS, seed: int = 0,
                        keys=MODALITIES) -> dict[str, np.ndarray]:
    """Sample ``n`` windows of ``n_obs_steps`` consecutive real observations.

    Args:
        episodes: a :class:`~forcediff.data.replay_buffer.ReplayBuffer` (``n_episodes``,
            ``get_episode``) or a list of episode dicts key -> (T, ...) arrays.
        n: number of windows (sampled uniformly over all valid window starts).

    Returns:
        key -> (n, n_obs_steps, ...) arrays.
    """
    if hasattr(episodes, "get_episode"):
        eps = [episodes.get_episode(i) for i in range(episodes.n_episodes)]
    else:
        eps = list(episodes)
    starts = [(e, t) for e, ep in enumerate(eps) for t in range(len(ep[keys[0]]) - n_obs_steps + 1)]
    if not starts:
        raise ValueError(f"no episode has {n_obs_steps} observations to build a window from")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(starts), size=n, replace=len(starts) < n)
    out = {}
    for k in keys:
        missing = [i for i, ep in enumerate(eps) if k not in ep]
        if missing:
            raise KeyError(f"episode {missing[0]} has no key '{k}'")
        out[k] = np.stack([np.asarray(eps[starts[i][0]][k][starts[i][1]:starts[i][1] + n_obs_steps])
                           for i in pick])
    return out


def _device(policy) -> torch.device:
    try:
        return next(policy.parameters()).device
    except (AttributeError, StopIteration):
        return torch.device("cpu")


@torch.no_grad()
def _predict(policy, obs: dict[str, np.ndarray], seed: int, batch_size: int) -> np.ndarray:
    dev = _device(policy)
    n = len(next(iter(obs.values())))
    chunks = []
    for c, lo in enumerate(range(0, n, batch_size)):
        batch = {k: torch.from_numpy(np.ascontiguousarray(v[lo:lo + batch_size])).to(dev)
                 for k, v in obs.items()}
        g = torch.Generator(device=dev).manual_seed(seed * 100_003 + c)
        chunks.append(policy.predict_action(batch, generator=g).detach().cpu().double().numpy())
    return np.concatenate(chunks)


def action_change(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Mean change between two (B, k, 8) action chunks: position (mm), yaw (deg), suction."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != 8:
        raise ValueError(f"action chunks must match and end in 8, got {a.shape} and {b.shape}")
    pos = np.linalg.norm(a[..., ACTION_POS] - b[..., ACTION_POS], axis=-1)
    dyaw = quat_to_yaw(a[..., ACTION_QUAT]) - quat_to_yaw(b[..., ACTION_QUAT])
    dyaw = np.abs((dyaw + np.pi) % (2 * np.pi) - np.pi)
    return {"pos_mm": float(1000 * pos.mean()), "yaw_deg": float(np.degrees(dyaw).mean()),
            "grip": float(np.abs(a[..., ACTION_GRIPPER] - b[..., ACTION_GRIPPER]).mean())}


def _replace(obs: dict, key: str, mode: str, rng: np.random.Generator) -> dict:
    out = dict(obs)
    x = obs[key]
    if mode == "mean":
        m = x.astype(np.float64).mean(axis=(0, 1), keepdims=True)
        if x.dtype.kind in "ui":
            m = np.round(m)
        if key == "tcp_pose":  # a mean of unit quaternions is not one: renormalise
            q = m[..., POSE_QUAT]
            m[..., POSE_QUAT] = q / max(float(np.linalg.norm(q)), 1e-12)
        out[key] = np.broadcast_to(m.astype(x.dtype), x.shape).copy()
    elif mode == "shuffle":
        n = len(x)
        perm = (np.arange(n) + rng.integers(1, n)) % n if n > 1 else np.arange(n)  # no fixed points
        out[key] = x[perm]
    else:
        raise ValueError(f"unknown mode '{mode}', expected one of {MODES}")
    return out


def masked_modalities(policy) -> list[str]:
    """Modalities the policy zero-masks (from its ``modalities`` attribute)."""
    mods = getattr(policy, "modalities", {}) or {}
    return [k for k, on in mods.items() if not on]


def modality_influence(policy, obs: dict[str, np.ndarray], name: str | None = None,
                       modalities=MODALITIES, modes=MODES, seed: int = 0,
                       batch_size: int = 32) -> InfluenceReport:
    """Measure each modality's influence on ``policy``'s action chunks.

    Args:
        policy: anything with ``predict_action(obs dict of (B, n_obs, ...) tensors,
            generator=...) -> (B, k, 8)``; evaluated under ``torch.no_grad``.
        obs: real observation windows, key -> (N, n_obs_steps, ...) numpy (schema dtypes),
            e.g. from :func:`observation_windows`. N >= 2 for ``shuffle``.
        name: policy name for the report.
    """
    missing = [k for k in modalities if k not in obs]
    if missing:
        raise KeyError(f"observation windows lack modality {missing}")
    if hasattr(policy, "eval"):
        policy.eval()
    base = _predict(policy, obs, seed, batch_size)
    noise = action_change(_predict(policy, obs, seed + 1, batch_size), base)
    rep = InfluenceReport(policy=name or getattr(policy, "name", type(policy).__name__),
                          n=len(base), noise=noise, masked=masked_modalities(policy))
    rng = np.random.default_rng(seed)
    for k in modalities:
        rep.effects[k] = {}
        for mode in modes:
            eff = action_change(_predict(policy, _replace(obs, k, mode, rng), seed, batch_size), base)
            eff["ratio"] = eff["pos_mm"] / noise["pos_mm"] if noise["pos_mm"] > 0 else float("nan")
            rep.effects[k][mode] = eff
    return rep


def influence_markdown(reports: dict[str, InfluenceReport], metric: str = "pos_mm") -> str:
    """One row per policy, one column per modality x mode: the mean action change
    (``metric``), with the sampling-noise floor; masked modalities marked (masked)."""
    if not reports:
        return ""
    any_rep = next(iter(reports.values()))
    cols = [(k, m) for k in any_rep.effects for m in any_rep.effects[k]]
    unit = {"pos_mm": "mm", "yaw_deg": "deg", "grip": ""}[metric]
    head = ["policy", "n", f"noise floor ({unit})", *(f"{k} {m}" for k, m in cols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in reports.items():
        cells = [name, str(r.n), f"{r.noise[metric]:.2f}"]
        for k, m in cols:
            v = r.effects[k][m][metric]
            cells.append(f"{v:.2f}" + (" (masked)" if k in r.masked else ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Mean change of the predicted action chunk ({metric}) when a modality is replaced by "
                 "its mean over the observation set (`mean`) or by another real observation's value "
                 "(`shuffle`), with the same diffusion noise; the noise floor is the change from a "
                 "different noise draw alone.")
    return "\n".join(lines) + "\n"


FLOOR_SHOWN_WITHIN = 100.0
"""The influence figure draws the noise floor when it is at most this many times its largest bar."""


def plot_influence(reports: dict[str, InfluenceReport], out_stem=None, mode: str = "shuffle"):
    """Bar chart per policy of pos_mm per modality (``mode``), each bar labelled in mm (a
    modality the policy does not see: "masked").

    The y axis is logarithmic and shared by the panels, so that a force input's millimetre
    stands beside the camera's and the TCP pose's centimetres: from half the smallest non-zero
    bar to twice the largest. The sampling-noise floor is a dashed line when it lies within
    :data:`FLOOR_SHOWN_WITHIN` times the largest bar, else written at the top of the panel as
    off scale (an untrained policy's floor can be a thousand times the bars)."""
    from forcediff.analysis.figures import pyplot

    plt = pyplot()

    names = list(reports)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3), squeeze=False, sharey=True)
    values = {n: [reports[n].effects[k][mode]["pos_mm"] for k in reports[n].effects] for n in names}
    positive = [v for vs in values.values() for v in vs if math.isfinite(v) and v > 0]
    biggest = max(positive, default=1.0)
    floors = {n: reports[n].noise["pos_mm"] for n in names}
    shown = {n: f for n, f in floors.items() if math.isfinite(f) and 0 < f <= FLOOR_SHOWN_WITHIN * biggest}
    lo = 0.5 * min(positive + list(shown.values()), default=0.5)
    hi = 2.0 * max([biggest, *shown.values()])
    for ax, name in zip(axes[0], names):
        mods = list(reports[name].effects)
        ax.set_yscale("log")
        ax.bar(range(len(mods)), [v if math.isfinite(v) and v > 0 else lo for v in values[name]],
               color="tab:blue")
        for i, (mod, v) in enumerate(zip(mods, values[name])):   # also of a bar too small for the axis
            label = "masked" if mod in reports[name].masked else f"{v:.2f}"
            ax.text(i, max(v, lo) if math.isfinite(v) else lo, label, ha="center", va="bottom", fontsize=7)
        if name in shown:
            ax.axhline(floors[name], color="k", ls="--", lw=1, label="noise floor")
        else:
            ax.text(0.5, 0.97, f"noise floor {floors[name]:.0f} mm (off scale)", transform=ax.transAxes,
                    ha="center", va="top", fontsize=7)
        ax.set_ylim(lo, hi)
        ax.set_xticks(range(len(mods)), mods, rotation=35, fontsize=8)
        ax.set_title(f"{name} ({mode})", fontsize=9)
    axes[0, 0].set_ylabel("Δ action position (mm)")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure(fig, out_stem)
    return fig
