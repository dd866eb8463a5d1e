"""Open-loop command error of a trained policy against the expert, on held-out demonstrations.

    python experiments/command_error.py CHECKPOINT [--dataset PATH] [--episodes 100,101] [--every 8]

For every chunk boundary t of the chosen episodes (every ``--every`` steps) the policy sees the
recorded observation history (t - 1, t) and predicts its 8-action chunk; the chunk is compared
with the 8 actions the expert actually commanded from t on. The table splits the steps into
*free* and *contact* (measured net force of the current observation above ``--contact`` N),
because a position error only costs force where the tool touches something: under the
simulator's Cartesian stiffness (3000 N/m) 1 cm of error against a blocked object is 30 N, above
the 26 N net-force limit.

Reported per group: median and 90th percentile of the position error (mm, Euclidean, and per
axis), yaw error (deg), suction-command disagreement (%), and the commanded lead of the expert
and of the policy (|command - current TCP position|, mm). Writes ``--out`` (JSON) when given.
Defaults to the validation episodes stored in the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.schema import ACTION_GRIPPER, ACTION_POS, ACTION_QUAT, OBS_KEYS, quat_to_yaw
from forcediff.workspace.checkpoint import load_checkpoint, load_policy

CONTACT_N = 5.0
"""Default net-force threshold (N) that separates free steps from contact steps (≈ 5σ of the
simulated wrench noise on one axis)."""


def chunk_windows(episode: dict[str, np.ndarray], every: int, n_obs: int, n_act: int):
    """Chunk-boundary steps t of one episode whose n_act following actions exist: (t, obs, act)
    with obs key -> (n_obs, ...) (the first frame repeated at t = 0, as the sampler pads)."""
    n = len(episode["action"])
    for t in range(0, n - n_act + 1, every):
        idx = np.clip(np.arange(t - n_obs + 1, t + 1), 0, n - 1)
        yield t, {k: episode[k][idx] for k in OBS_KEYS}, episode["action"][t:t + n_act]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a)))


def net_force(wrench: np.ndarray) -> np.ndarray:
    """|F| of (..., 6) wrench rows, N."""
    return np.linalg.norm(wrench[..., :3], axis=-1)


def path_steps(positions: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(k,) distances between consecutive commanded positions (k, 3), the first from ``start``."""
    return np.linalg.norm(np.diff(positions, axis=0, prepend=start[None]), axis=-1)


def measure(policy, buffer: ReplayBuffer, episodes, every: int = 8, contact_n: float = CONTACT_N,
            seed: int = 0, batch: int = 16) -> dict:
    """Per-step errors of ``policy``'s chunks against the recorded expert chunks.

    Returns a dict of arrays over all compared actions: ``pos_err`` (N, 3) m, ``yaw_err`` (N,)
    rad, ``grip_diff`` (N,) bool, ``contact`` (N,) bool, ``lead_expert`` / ``lead_policy`` (N,) m
    (commanded position minus the TCP at the chunk's observation), ``step_expert`` /
    ``step_policy`` (N,) m (distance from the previous command of the chunk, the first from
    the TCP: how smooth the commanded path is).
    """
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for e in episodes:
        ep = buffer.get_episode(int(e))
        wins = list(chunk_windows(ep, every, policy.n_obs_steps, policy.n_action_steps))
        for s in range(0, len(wins), batch):
            part = wins[s:s + batch]
            obs = {k: torch.from_numpy(np.stack([w[1][k] for w in part])) for k in OBS_KEYS}
            pred = policy.predict_action(obs, generator=gen).numpy()
            for (_, o, act), p in zip(part, pred):
                cur = o["tcp_pose"][-1, :3]
                rows.append(dict(
                    pos_err=p[:, ACTION_POS] - act[:, ACTION_POS],
                    yaw_err=wrap_angle(quat_to_yaw(p[:, ACTION_QUAT]) - quat_to_yaw(act[:, ACTION_QUAT])),
                    grip_diff=(p[:, ACTION_GRIPPER] > 0.5) != (act[:, ACTION_GRIPPER] > 0.5),
                    contact=np.full(len(act), net_force(o["wrench"][-1]) > contact_n),
                    lead_expert=np.linalg.norm(act[:, ACTION_POS] - cur, axis=-1),
                    lead_policy=np.linalg.norm(p[:, ACTION_POS] - cur, axis=-1),
                    step_expert=path_steps(act[:, ACTION_POS], cur),
                    step_policy=path_steps(p[:, ACTION_POS], cur)))
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def summarise(m: dict) -> dict:
    """Medians and 90th percentiles per group ('all', 'free', 'contact'), in mm / deg / %."""
    out = {}
    groups = (("all", np.ones_like(m["contact"])), ("free", ~m["contact"]), ("contact", m["contact"]))
    for name, sel in groups:
        if not sel.any():
            continue
        err = m["pos_err"][sel] * 1000.0
        norm = np.linalg.norm(err, axis=-1)
        out[name] = {
            "n_actions": int(sel.sum()),
            "pos_err_mm_median": float(np.median(norm)), "pos_err_mm_p90": float(np.percentile(norm, 90)),
            **{f"{ax}_err_mm_median": float(np.median(np.abs(err[:, i]))) for i, ax in enumerate("xyz")},
            "yaw_err_deg_median": float(np.degrees(np.median(np.abs(m["yaw_err"][sel])))),
            "grip_disagree_pct": float(100.0 * m["grip_diff"][sel].mean()),
            "lead_expert_mm_median": float(1000.0 * np.median(m["lead_expert"][sel])),
            "lead_policy_mm_median": float(1000.0 * np.median(m["lead_policy"][sel])),
            "step_expert_mm_p90": float(1000.0 * np.percentile(m["step_expert"][sel], 90)),
            "step_policy_mm_p90": float(1000.0 * np.percentile(m["step_policy"][sel], 90)),
        }
    return out


def format_table(summary: dict) -> str:
    cols = ["n_actions", "pos_err_mm_median", "pos_err_mm_p90", "x_err_mm_median", "y_err_mm_median",
            "z_err_mm_median", "yaw_err_deg_median", "grip_disagree_pct", "lead_expert_mm_median",
            "lead_policy_mm_median", "step_expert_mm_p90", "step_policy_mm_p90"]
    lines = ["| group | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for g, row in summary.items():
        lines.append(f"| {g} | " + " | ".join(f"{row[c]:.3g}" for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--dataset", default=None, help="replay buffer (default: the checkpoint's)")
    ap.add_argument("--episodes", default=None,
                    help="comma-separated episode indices (default: its validation ones)")
    ap.add_argument("--every", type=int, default=8, help="compare a chunk every N steps")
    ap.add_argument("--contact", type=float, default=CONTACT_N, help="contact threshold on |F|, N")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=None, help="write the summary as JSON here")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    ck = load_checkpoint(a.checkpoint)
    dataset = a.dataset or ck["dataset"]["path"]
    episodes = [int(x) for x in a.episodes.split(",")] if a.episodes else ck["dataset"]["val_episodes"]
    if not episodes:
        print("error: no episodes to compare (the checkpoint has no validation episodes; give --episodes)",
              file=sys.stderr)
        return 2
    policy = load_policy(a.checkpoint)
    buffer = ReplayBuffer.open(dataset, mode="r")
    summary = summarise(measure(policy, buffer, episodes, a.every, a.contact))
    summary["checkpoint"], summary["episodes"] = str(a.checkpoint), episodes
    print(format_table({k: v for k, v in summary.items() if isinstance(v, dict)}))
    if a.out:
        Path(a.out).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
