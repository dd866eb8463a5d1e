"""Measure the scripted expert on unseen scenes (the evaluation seed range).

    python experiments/expert_study.py --n 100 --workers 2 --out outputs/expert_study
    python experiments/expert_study.py --n 20 --params '{"shove_weight": 0.0}'
    python experiments/expert_study.py --n 0 --video 3      # only a video of 3 episodes

Runs ``ScriptedExpert`` on scenes ``forcediff.task.eval_seed(start) ... eval_seed(start+n-1)``
(never hand-picked) in worker processes and prints/writes: success rate (within 120 s and
within the force limits), excessive-force rate (and which limit), timeout rate, median
success time (sim s), failed reactions (``forcediff.analysis.reactions``), wall time, and one
row per scene (``per_scene.csv``, ``summary.json``). ``--video K`` writes an mp4 of the first
K scenes: the external (overhead) view beside the eye-in-hand view (``forcediff.analysis.video``).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

_W: dict = {}


def _init(params: dict, camera: bool) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert

    _W["env"] = CabinetEnv(sensor_noise=True, camera=camera)
    _W["agent"] = ScriptedExpert(env=_W["env"], **params)


def _run(seed: int) -> dict:
    from forcediff.analysis.reactions import failed_reactions
    from forcediff.rollout import run_episode
    from forcediff.task import EVAL_SEED_START

    env, agent = _W["env"], _W["agent"]
    t0 = time.perf_counter()
    r = run_episode(env, agent, seed=seed, record=False)
    fr = failed_reactions(r.traces["f_net"], r.traces["f_peak"], r.traces["tcp_pos"])
    phases = [p for _, p in agent.events]
    return {
        "scene": seed - EVAL_SEED_START, "seed": seed, "outcome": r.outcome.value, "limit": r.limit or "",
        "success_time": r.success_time, "sim_time": round(r.sim_time, 2),
        "wall_time": round(time.perf_counter() - t0, 2),
        "failed_reactions": fr.count, "max_f_net": round(float(r.traces["f_net"].max()), 2),
        "max_f_peak": round(float(r.traces["f_peak"].max()), 2),
        "max_i_net": round(float(np.nanmax(r.traces["i_net"])), 2) if r.n_steps else 0.0,
        "max_i_peak": round(float(np.nanmax(r.traces["i_peak"])), 2) if r.n_steps else 0.0,
        "reentries": phases.count("reenter"), "grasped": "retract" in phases,
        "grasp_time": next((t for t, p in agent.events if p == "retract"), ""),
        "extractions": phases.count("extract"),
        "gave_up": next((t for t, p in agent.events if p == "give_up"), ""),
        "lookahead_sims": agent.n_evals,
        "line_probes": agent.n_probes,
        "probe_sims": agent.n_probe_evals,
        "closest_to_grasp_cm": round(100 * agent.closest, 1) if np.isfinite(agent.closest) else "",
        "target": env.scene.target.kind, "target_cell": str(env.scene.target.cell),
    }


def summarize(rows: list[dict], wall: float) -> dict:
    """Aggregate per-scene rows into the study's headline figures."""
    n = len(rows)
    succ = [r for r in rows if r["outcome"] == "success"]
    exc = [r for r in rows if r["outcome"] == "excessive_force"]
    tout = [r for r in rows if r["outcome"] == "timeout"]
    st = [r["success_time"] for r in succ]
    wall_ep = sum(r["wall_time"] for r in rows)
    return {
        "n_scenes": n,
        "success_rate": len(succ) / n if n else 0.0,
        "excessive_force_rate": len(exc) / n if n else 0.0,
        "excessive_force_by_limit": {k: sum(r["limit"] == k for r in exc)
                                     for k in sorted({r["limit"] for r in exc})},
        "timeout_rate": len(tout) / n if n else 0.0,
        "fault_rate": sum(r["outcome"] == "fault" for r in rows) / n if n else 0.0,
        "median_success_time_s": float(np.median(st)) if st else None,
        "failed_reactions_total": int(sum(r["failed_reactions"] for r in rows)),
        "grasped_rate": sum(bool(r["grasped"]) for r in rows) / n if n else 0.0,
        "wall_time_s": round(wall, 1),
        "episode_wall_time_sum_s": round(wall_ep, 1),
        "wall_per_success_s": round(wall_ep / len(succ), 1) if succ else None,
        "success_wall_median_s": (float(np.median([r["wall_time"] for r in succ]))
                                  if succ else None),
    }


def write_video(path: Path, seeds: list[int], params: dict, max_steps: int | None = None) -> Path:
    """mp4 of the expert on ``seeds``: overhead view beside the eye-in-hand camera."""
    from forcediff.analysis.video import side_by_side, write_mp4
    from forcediff.rollout import run_episode
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert

    env = CabinetEnv(sensor_noise=True, camera=True, render_size=(400, 480))
    agent = ScriptedExpert(env=env, **params)
    frames: list[np.ndarray] = []

    def on_step(obs, info):
        frames.append(side_by_side(env.render_view("overhead"), obs["camera"]))

    for s in seeds:
        r = run_episode(env, agent, seed=s, record=False, on_step=on_step, max_steps=max_steps)
        print(f"video: seed {s} {r.outcome.value} t={r.sim_time:.1f} s", flush=True)
        if frames:
            frames += [frames[-1]] * 10  # hold the last frame 1 s between episodes
    env.close()
    return write_mp4(path, frames, fps=10)


def main(argv=None) -> dict:
    from forcediff.task import eval_seed

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20, help="scenes (eval_seed(start) ...)")
    ap.add_argument("--start", type=int, default=0, help="first evaluation-scene index")
    ap.add_argument("--scenes", type=str, default="",
                    help="comma-separated evaluation-scene indices instead of --start/--n "
                    "(e.g. re-run the failures of a study)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--params", type=str, default="{}", help="ScriptedExpert kwargs (JSON)")
    ap.add_argument("--camera", action="store_true", help="render the eye-in-hand camera "
                    "(as collection does; the expert does not need it)")
    ap.add_argument("--out", type=str, default="outputs/expert_study")
    ap.add_argument("--video", type=int, default=0, help="episodes in the video (0: none)")
    args = ap.parse_args(argv)
    params = json.loads(args.params)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.scenes:
        try:
            indices = [int(x) for x in args.scenes.split(",") if x.strip()]
        except ValueError:
            ap.error(f"--scenes takes comma-separated integers, got {args.scenes!r}")
        if any(i < 0 for i in indices):
            ap.error("--scenes: indices must be >= 0")
    else:
        indices = list(range(args.start, args.start + args.n))
    seeds = [eval_seed(i) for i in indices]
    rows: list[dict] = []
    t0 = time.perf_counter()
    if seeds:
        if args.workers <= 1:
            _init(params, args.camera)
            it = map(_run, seeds)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(args.workers, _init, (params, args.camera))
            it = pool.imap(_run, seeds)
        with open(out / "per_scene.csv", "w", newline="") as f:
            w = None
            for row in it:
                rows.append(row)
                if w is None:
                    w = csv.DictWriter(f, fieldnames=list(row))
                    w.writeheader()
                w.writerow(row)
                f.flush()
                print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
        if pool is not None:
            pool.close()
            pool.join()
    summary = summarize(rows, time.perf_counter() - t0) if rows else {}
    summary["params"] = params
    summary["seeds"] = (f"eval_seed(i) for i in {indices}" if args.scenes else
                        f"eval_seed({args.start}) .. eval_seed({args.start + args.n - 1})")
    if rows:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary, indent=2))
    if args.video:
        vseeds = [eval_seed(args.start + i) for i in range(args.video)]
        p = write_video(out / "expert_episodes.mp4", vseeds, params)
        print(f"video: {p}")
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
