"""Measure a demonstrator (the operator or the oracle) per attempt on chosen scenes: success,
length, force warnings (80 % crossings), reactions within 0.8 s, failed reactions, peak forces,
how often the first 3 s move away from the target's lane; and the force–motion heatmap.

    python experiments/operator_study.py --agent operator --density desk --scenes 0-19 --workers 2
    python experiments/operator_study.py --agent oracle --density desk --scenes 0-9
    python experiments/operator_study.py --heatmap outputs/operator_study/desk_operator.json \
        outputs/operator_study/desk_oracle.json
    python experiments/operator_study.py --buffer data/sim_cabinet_desk_operator/demos.zarr --density desk

Scenes are training seeds (``task.train_seed``); ``--eval`` uses ``eval_seed`` (tune only on
40–99). Desk physics (kp_lin 1000, damping 87) at both densities. Results: one JSON per run
under ``outputs/operator_study/`` with per-scene rows and the summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.analysis.reactions import (  # noqa: E402
    MIN_REACTION_DISPLACEMENT,  # noqa: E402
    REACTION_STEPS,
    count_failed_reactions,
    displacement_next,
)
from forcediff.safety import F_NET, F_PEAK, WARNING_FRACTION  # noqa: E402

OUT = Path("outputs/operator_study")
DENSITY = {"desk": (16, 20), "paper": (25, 28)}
DESK_HOME = {"home_dwell_s": 1.6, "home_lift_m": 0.015, "home_settle_m": 0.01}
AGENTS = {"operator": {"_target_": "forcediff.operator.agent.OperatorAgent", **DESK_HOME},
          "oracle": {"_target_": "forcediff.sim.expert.ScriptedExpert", "max_extract": 0,
                     "release_sealed": True, **DESK_HOME}}
LANE_AWAY_M = 0.03
FIRST_S = 3.0


def warnings_and_reactions(f_net, f_peak, tcp_pos) -> tuple[int, int]:
    """Warning onsets (either instantaneous force rising past 80 % of its threshold) and those
    followed by >= 0.5 cm of TCP motion within 0.8 s."""
    over = (np.asarray(f_net) >= WARNING_FRACTION * F_NET) | (np.asarray(f_peak) >= WARNING_FRACTION * F_PEAK)
    onsets = np.flatnonzero(over & ~np.r_[False, over[:-1]])
    disp = displacement_next(tcp_pos, REACTION_STEPS)
    judged = [t for t in onsets if np.isfinite(disp[t])]
    return len(onsets), int(sum(disp[t] >= MIN_REACTION_DISPLACEMENT for t in judged))


def lane_away(tcp_pos, target_y: float) -> bool:
    """In the first 3 s the TCP gets more than 30 mm further from the target's lane than it started."""
    y = np.asarray(tcp_pos)[: int(FIRST_S * 10) + 1, 1]
    return bool(np.max(np.abs(y - target_y)) - abs(y[0] - target_y) > LANE_AWAY_M)


_W: dict = {}


def _init(agent: str, density: str, overrides: dict | None = None) -> None:
    from forcediff.collect import build
    from forcediff.sim import CabinetEnv
    from forcediff.workers import set_worker_threads

    set_worker_threads(1)
    _W["env"] = CabinetEnv(sensor_noise=True, n_obstacles=DENSITY[density],
                           physics={"kp_lin": 1000.0, "damping_lin": 87.0})
    _W["agent"] = build({**AGENTS[agent], **(overrides or {})}, env=_W["env"])


def _episode(seed: int) -> dict:
    from forcediff.rollout import run_episode

    env = _W["env"]
    t0 = time.perf_counter()
    r = run_episode(env, _W["agent"], seed=seed, record=False)
    tr = r.traces
    n_warn, n_react = warnings_and_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"])
    return {"seed": seed, "outcome": r.outcome.value, "limit": r.limit, "sim_time": round(r.sim_time, 1),
            "steps": r.n_steps, "wall_s": round(time.perf_counter() - t0, 1),
            "warnings": n_warn, "reacted": n_react,
            "failed_reactions": count_failed_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"]),
            "peak_f_net": round(float(tr["f_net"].max()), 2), "peak_f_peak": round(float(tr["f_peak"].max()), 2),
            "tcp_pos": np.round(tr["tcp_pos"], 4).tolist(), "f_net": np.round(tr["f_net"], 2).tolist(),
            "f_peak": np.round(tr["f_peak"], 2).tolist()}


def _target_y(seed: int, density: str) -> float:
    from forcediff.sim.scene import sample_scene

    scene = sample_scene(seed, n_obstacles=DENSITY[density])
    return float(next(o.y for o in scene.objects if o.kind.startswith("red")))


def summary(rows: list[dict]) -> dict:
    """Per-attempt success and the force figures over the successful episodes (the kept
    demonstrations) and over all attempts."""
    ok = [r for r in rows if r["outcome"] == "success"]
    out = {"attempts": len(rows), "successes": len(ok),
           "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in sorted({r["outcome"] for r in rows})},
           "limits": {str(k): sum(str(r["limit"]) == k for r in rows) for k in sorted({str(r["limit"]) for r in rows})}}
    for name, group in (("kept", ok), ("all", rows)):
        if not group:
            continue
        out[name] = {
            "median_steps": float(np.median([r["steps"] for r in group])),
            "median_success_time_s": float(np.median([r["sim_time"] for r in group])),
            "with_warning": sum(r["warnings"] > 0 for r in group),
            "warnings": sum(r["warnings"] for r in group),
            "reacted_within_0.8s": sum(r["reacted"] for r in group),
            "episodes_with_reaction": sum(r["reacted"] > 0 for r in group),
            "failed_reactions": sum(r["failed_reactions"] for r in group),
            "median_peak_f_net": float(np.median([r["peak_f_net"] for r in group])),
            "max_peak_f_net": float(max(r["peak_f_net"] for r in group)),
            "median_peak_f_peak": float(np.median([r["peak_f_peak"] for r in group])),
            "lane_away_first_3s": sum(bool(r["lane_away"]) for r in group),
            "median_wall_s": float(np.median([r["wall_s"] for r in group])),
        }
    return out


def run(agent: str, density: str, scenes: list[int], eval_scenes: bool, workers: int,
        overrides: dict | None = None, tag: str = "") -> Path:
    from tqdm.auto import tqdm

    from forcediff.task import eval_seed, train_seed
    from forcediff.workers import process_pool

    seeds = [(eval_seed if eval_scenes else train_seed)(i) for i in scenes]
    rows = []
    if workers <= 1:
        _init(agent, density, overrides)
        results = (_episode(s) for s in seeds)
        for r in tqdm(results, total=len(seeds), desc=f"{agent} {density}"):
            rows.append(r)
    else:
        with process_pool(workers, _init, (agent, density, overrides)) as pool:
            for r in tqdm(pool.map(_episode, seeds), total=len(seeds), desc=f"{agent} {density}"):
                rows.append(r)
    for r in rows:
        r["lane_away"] = lane_away(r["tcp_pos"], _target_y(r["seed"], density))
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{density}_{agent}{'_eval' if eval_scenes else ''}{tag}.json"
    summ = summary(rows)
    path.write_text(json.dumps({"agent": agent, "density": density, "scenes": scenes, "overrides": overrides or {},
                                "eval_scenes": eval_scenes, "summary": summ, "rows": rows}))
    print(json.dumps(summ, indent=1))
    print("per scene:", " ".join(f"{r['seed']}:{r['outcome'][:4]}" for r in rows))
    return path


def heatmap(paths: list[str], out_stem: str) -> None:
    """Force–motion heatmap of the successful episodes of each run, one row per run."""
    from forcediff.analysis.heatmaps import force_motion_samples, plot_force_motion

    samples = {}
    for p in paths:
        d = json.loads(Path(p).read_text())
        eps = [{k: np.asarray(r[k]) for k in ("f_net", "f_peak", "tcp_pos")}
               for r in d["rows"] if r["outcome"] == "success"]
        samples[f"{d['agent']} ({d['density']})"] = force_motion_samples(eps)
    plot_force_motion(samples, out_stem)
    print(f"wrote {out_stem}.png")


def buffer_rows(path: str, density: str) -> Path:
    """The same figures for the demonstrations of a replay buffer (e.g. a collection made with
    the real CLI): every kept episode's recorded wrench, tactile and TCP pose."""
    from forcediff.analysis.demonstrations import demonstration_traces
    from forcediff.collect import ATTEMPTS_LOG
    from forcediff.data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.open(path, mode="r")
    seeds = buf.meta_values("seed")
    rows = []
    for i, tr in enumerate(demonstration_traces(buf, range(buf.n_episodes))):
        n_warn, n_react = warnings_and_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"])
        rows.append({"seed": int(seeds[i]), "outcome": "success", "limit": None, "steps": len(tr["f_net"]),
                     "sim_time": len(tr["f_net"]) / 10, "wall_s": 0.0, "warnings": n_warn, "reacted": n_react,
                     "failed_reactions": count_failed_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"]),
                     "peak_f_net": float(np.max(tr["f_net"])), "peak_f_peak": float(np.max(tr["f_peak"])),
                     "lane_away": lane_away(tr["tcp_pos"], _target_y(int(seeds[i]), density)),
                     "tcp_pos": tr["tcp_pos"].tolist(), "f_net": tr["f_net"].tolist(), "f_peak": tr["f_peak"].tolist()})
    attempts = [json.loads(line) for line in (Path(path) / ATTEMPTS_LOG).read_text().splitlines() if line.strip()]
    summ = {"buffer": str(path), "attempts_logged": len(attempts),
            "kept": sum(bool(a.get("kept")) for a in attempts),
            "discard_reasons": {r: sum(a.get("reason") == r for a in attempts if not a.get("kept"))
                                for r in sorted({str(a.get("reason")) for a in attempts if not a.get("kept")})},
            "demonstrations": summary(rows)["kept"]}
    OUT.mkdir(parents=True, exist_ok=True)
    out = OUT / f"{density}_buffer.json"
    out.write_text(json.dumps({"agent": "collected", "density": density, "summary": summ, "rows": rows}))
    print(json.dumps(summ, indent=1))
    return out


def scene_list(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", choices=sorted(AGENTS), default="operator")
    ap.add_argument("--density", choices=sorted(DENSITY), default="desk")
    ap.add_argument("--scenes", default="0-19", help="scene indices, e.g. 0-19 or 0,3,5")
    ap.add_argument("--eval", action="store_true", help="eval_seed scenes (tune only on 40-99)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--heatmap", nargs="+", help="JSON results to draw side by side")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="agent settings, e.g. push_lead_m=0.02 (numbers)")
    ap.add_argument("--buffer", help="a replay buffer of demonstrations to measure instead of running episodes")
    ap.add_argument("--out", default=str(OUT / "force_motion"))
    a = ap.parse_args()
    if a.heatmap:
        heatmap(a.heatmap, a.out)
        return
    if a.buffer:
        buffer_rows(a.buffer, a.density)
        return
    overrides = {k: float(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    tag = "".join(f"_{k}{v:g}" for k, v in overrides.items())
    run(a.agent, a.density, scene_list(a.scenes), a.eval, a.workers, overrides, tag)


if __name__ == "__main__":
    main()
