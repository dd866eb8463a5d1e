"""Does a trained policy reproduce its own demonstrations? Closed loop on their scenes.

    python experiments/training_scenes.py CHECKPOINT DATASET [--episodes 0-7] [--max-steps N]

Runs CHECKPOINT (a run's ``checkpoints/best/`` export or a ``.pt``) closed loop on the scenes of
demonstrations of DATASET (the buffer it was trained on; each episode's ``seed`` metadata), in
the checkpoint's training env, one episode at a time, and prints each outcome beside the
demonstration's own. The first ``task.n_demos`` episodes of a buffer are the training ones, the
rest validation. A policy that fails on the scenes it was trained on is limited by fitting or by
closed-loop drift, not by generalisation to unseen scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def episode_range(text: str) -> list[int]:
    """``"0-7"`` -> [0, ..., 7]; ``"3,5,9"`` -> [3, 5, 9] (episode indices of the buffer)."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise argparse.ArgumentTypeError(f"episodes: {text!r} is not like 0-7 or 3,5,9") from None
        if first < 0 or last < first:
            raise argparse.ArgumentTypeError(f"episodes: bad range {part!r}")
        out.extend(range(first, last + 1))
    return out


TABLE_HEAD = ("| episode | seed | demo | demo steps | policy | policy steps | peak net force (N) |\n"
              "|---|---|---|---|---|---|---|")


def replay_scenes(env, agent, demos: dict, max_steps: int | None = None, on_row=None) -> list[dict]:
    """Run ``agent`` once on the scene of every demonstration ``{episode index: its metadata}``
    (``seed``, ``outcome``, ``length``); one row per episode: the demonstration's outcome and
    steps beside the agent's, and the agent's peak measured net force (N)."""
    from forcediff.rollout import run_episode

    rows = []
    for i, demo in demos.items():
        res = run_episode(env, agent, seed=int(demo["seed"]), record=False, max_steps=max_steps)
        row = {"episode": i, "seed": int(res.seed), "demo_outcome": demo.get("outcome"),
               "demo_steps": demo.get("length"), "outcome": str(res.outcome.value), "n_steps": res.n_steps,
               "max_f_net": float(res.traces["f_net"].max())}
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def table_row(r: dict) -> str:
    """One markdown row of :data:`TABLE_HEAD`."""
    return (f"| {r['episode']} | {r['seed']} | {r['demo_outcome']} | {r['demo_steps']} | {r['outcome']} | "
            f"{r['n_steps']} | {r['max_f_net']:.1f} |")


def main(argv=None) -> int:
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workspace.evaluate import build_spec, checkpoint_info, evaluation_env, policy_agent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--episodes", type=episode_range, default=episode_range("0-7"),
                    help="buffer episode indices, e.g. 0-7 or 3,5,9 (default 0-7)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="cut episodes here (default: the task's 120 s)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)

    with ReplayBuffer.open(a.dataset) as buf:
        bad = [i for i in a.episodes if not 0 <= i < buf.n_episodes]
        if bad:
            raise SystemExit(f"{a.dataset} holds {buf.n_episodes} episodes; no episode {bad}")
        demos = {i: buf.episode_meta(i) for i in a.episodes}
    env = build_spec(evaluation_env(None, [checkpoint_info(a.checkpoint)]))
    agent = policy_agent(a.checkpoint, device="cpu")
    print(TABLE_HEAD)
    rows = replay_scenes(env, agent, demos, a.max_steps,
                         on_row=lambda r: print(table_row(r), flush=True))
    wins = sum(r["outcome"] == "success" for r in rows)
    print(f"\n{wins} of {len(rows)} demonstration scenes retrieved by the policy.")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
