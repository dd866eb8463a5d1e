"""Measure a demonstrator (the operator or the oracle) per attempt on chosen scenes: success,
length, force warnings (80 % crossings), reactions within 0.8 s, failed reactions, peak forces,
how often the first 3 s move away from the target's lane; and the force–motion heatmap.

    python experiments/operator_study.py --agent operator --density desk --scenes 0-19 --workers 2
    python experiments/operator_study.py --agent oracle --density desk --scenes 0-9
    python experiments/operator_study.py --heatmap outputs/operator_study/desk_operator.json \
        outputs/operator_study/desk_oracle.json
    python experiments/operator_study.py --buffer data/sim_cabinet_desk_operator/demos.zarr \
        --density desk
    python experiments/operator_study.py --perturb --scenes 20-39     # the desk perturbation
    python experiments/operator_study.py --perturb offsets            # with chunk offsets too
    python experiments/operator_study.py --arm paper --density paper  # the 3000 N/m arm

Scenes are training seeds (``task.train_seed``); ``--eval`` uses ``eval_seed`` (tune only on
40–99). The operator at the desk arm is the desk scale's (``conf/scale/desk.yaml``: its home
conventions and the pushes' 2 cm lead); ``--set`` changes its settings. Desk physics (kp_lin
1000, damping 87) at both densities unless ``--arm paper`` (the simulator's default 3000 N/m);
``--perturb`` executes every chunk through the desk scale's collection perturbation
(``conf/scale/desk.yaml``, ``task.collect_perturbation``: the overshoot past home;
``--perturb offsets``: sideways chunk offsets too, as the oracle's desk demonstrations).
Results: one JSON per run under ``outputs/operator_study/`` with per-scene rows and the summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.analysis.reactions import (  # noqa: E402
    MIN_REACTION_DISPLACEMENT,
    REACTION_STEPS,
    count_failed_reactions,
    displacement_next,
)
from forcediff.safety import F_NET, F_PEAK, WARNING_FRACTION  # noqa: E402

OUT = Path("outputs/operator_study")
ROOT = Path(__file__).resolve().parents[1]
DENSITY = {"desk": (16, 20), "paper": (25, 28)}
ARMS = {"desk": {"kp_lin": 1000.0, "damping_lin": 87.0}, "paper": {}}
"""TCP stiffness / damping: the desk scale's 1000 N/m arm, or the simulator's default 3000 N/m."""
DESK_HOME = {"home_dwell_s": 1.6, "home_lift_m": 0.015, "home_settle_m": 0.01}
AGENTS = {"operator": {"_target_": "forcediff.operator.agent.OperatorAgent", **DESK_HOME},
          "oracle": {"_target_": "forcediff.sim.expert.ScriptedExpert", "max_extract": 0,
                     "release_sealed": True, **DESK_HOME}}
LANE_AWAY_M = 0.03
FIRST_S = 3.0


def warnings_and_reactions(f_net, f_peak, tcp_pos) -> tuple[int, int]:
    """Warning onsets (either instantaneous force rising past 80 % of its threshold) and those
    followed by >= 0.5 cm of TCP motion within 0.8 s."""
    over = np.asarray(f_net) >= WARNING_FRACTION * F_NET
    over |= np.asarray(f_peak) >= WARNING_FRACTION * F_PEAK
    onsets = np.flatnonzero(over & ~np.r_[False, over[:-1]])
    disp = displacement_next(tcp_pos, REACTION_STEPS)
    judged = [t for t in onsets if np.isfinite(disp[t])]
    return len(onsets), int(sum(disp[t] >= MIN_REACTION_DISPLACEMENT for t in judged))


def lane_away(tcp_pos, target_y: float) -> bool:
    """In the first 3 s the TCP gets more than 30 mm further from the target's lane than it started."""
    y = np.asarray(tcp_pos)[: int(FIRST_S * 10) + 1, 1]
    return bool(np.max(np.abs(y - target_y)) - abs(y[0] - target_y) > LANE_AWAY_M)


_W: dict = {}


def desk_perturbation() -> dict:
    """The desk scale's collection perturbation (``conf/scale/desk.yaml``)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "conf/scale/desk.yaml")
    return dict(OmegaConf.to_container(cfg.task.collect_perturbation))


def agent_spec(agent: str, arm: str = "desk") -> dict:
    """The Hydra spec of ``agent``: the operator at the desk arm is the desk scale's
    (``conf/scale/desk.yaml``: its home conventions and its pushes' 2 cm lead); at the paper's
    arm, and the oracle, :data:`AGENTS`."""
    if agent != "operator" or arm != "desk":
        return dict(AGENTS[agent])
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "conf/scale/desk.yaml")
    return {**AGENTS[agent], **OmegaConf.to_container(cfg.task.agent)}


PERTURBATIONS = ("desk", "offsets")
"""``desk``: the desk scale's collection perturbation (``conf/scale/desk.yaml``: the overshoot
past home, no chunk offsets); ``offsets``: the same with sideways offsets in 40 % of the chunks
(``p_chunk`` 0.4, the desk perturbation of the oracle's demonstrations)."""
OFFSETS_P_CHUNK = 0.4


def perturbation(kind: str | None) -> dict | None:
    """The perturbation settings of ``kind`` (:data:`PERTURBATIONS`), None for none."""
    if kind is None:
        return None
    if kind not in PERTURBATIONS:
        raise ValueError(f"perturbation {kind!r}: choose one of {PERTURBATIONS}")
    cfg = desk_perturbation()
    return {**cfg, "p_chunk": OFFSETS_P_CHUNK} if kind == "offsets" else cfg


def env_spec(density: str, arm: str = "desk", perturb: str | None = None) -> dict:
    """The Hydra spec of the study's env: sensor noise, camera, ``density``, ``arm``; wrapped in
    the perturbation ``perturb`` (:data:`PERTURBATIONS`) unless None."""
    from forcediff.perturbation import perturbed_env_spec

    spec = {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True,
            "n_obstacles": list(DENSITY[density]), "physics": dict(ARMS[arm])}
    return perturbed_env_spec(spec, perturbation(perturb))


def _init(agent: str, density: str, overrides: dict | None = None, arm: str = "desk",
          perturb: str | None = None) -> None:
    from forcediff.collect import build
    from forcediff.workers import set_worker_threads

    set_worker_threads(1)
    _W["env"] = build(env_spec(density, arm, perturb))
    _W["agent"] = build({**agent_spec(agent, arm), **(overrides or {})}, env=_W["env"])


def _episode(seed: int) -> dict:
    from forcediff.rollout import run_episode

    env = _W["env"]
    t0 = time.perf_counter()
    r = run_episode(env, _W["agent"], seed=seed, record=False)
    tr = r.traces
    n_warn, n_react = warnings_and_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"])
    return {"seed": seed, "outcome": r.outcome.value, "limit": r.limit,
            "sim_time": round(r.sim_time, 1), "steps": r.n_steps,
            "wall_s": round(time.perf_counter() - t0, 1), "warnings": n_warn, "reacted": n_react,
            "failed_reactions": count_failed_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"]),
            "peak_f_net": round(float(tr["f_net"].max()), 2),
            "peak_f_peak": round(float(tr["f_peak"].max()), 2),
            "rules": dict(Counter(getattr(_W["agent"], "log", []))),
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
    outcomes = sorted({r["outcome"] for r in rows})
    limits = sorted({str(r["limit"]) for r in rows})
    out = {"attempts": len(rows), "successes": len(ok),
           "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in outcomes},
           "limits": {k: sum(str(r["limit"]) == k for r in rows) for k in limits}}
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
            "share_with_reaction": round(sum(r["reacted"] > 0 for r in group) / len(group), 3),
            "failed_reactions": sum(r["failed_reactions"] for r in group),
            "median_peak_f_net": float(np.median([r["peak_f_net"] for r in group])),
            "max_peak_f_net": float(max(r["peak_f_net"] for r in group)),
            "median_peak_f_peak": float(np.median([r["peak_f_peak"] for r in group])),
            "lane_away_first_3s": sum(bool(r["lane_away"]) for r in group),
            "median_wall_s": float(np.median([r["wall_s"] for r in group])),
        }
    return out


def run(agent: str, density: str, scenes: list[int], eval_scenes: bool, workers: int,
        overrides: dict | None = None, tag: str = "", arm: str = "desk", perturb: str | None = None) -> Path:
    """Run ``agent`` on ``scenes`` and write the JSON of per-scene rows and the summary."""
    from tqdm.auto import tqdm

    from forcediff.task import eval_seed, train_seed
    from forcediff.workers import process_pool

    seeds = [(eval_seed if eval_scenes else train_seed)(i) for i in scenes]
    init_args = (agent, density, overrides, arm, perturb)
    rows = []
    desc = f"{agent} {density}"
    if workers <= 1:
        _init(*init_args)
        for r in tqdm((_episode(s) for s in seeds), total=len(seeds), desc=desc):
            rows.append(r)
    else:
        with process_pool(workers, _init, init_args) as pool:
            for r in tqdm(pool.map(_episode, seeds), total=len(seeds), desc=desc):
                rows.append(r)
    for r in rows:
        r["lane_away"] = lane_away(r["tcp_pos"], _target_y(r["seed"], density))
    OUT.mkdir(parents=True, exist_ok=True)
    perturbed = "" if perturb is None else "_perturbed" if perturb == "desk" else f"_perturbed-{perturb}"
    name = (f"{density}_{agent}{'_eval' if eval_scenes else ''}{'_arm-paper' if arm == 'paper' else ''}"
            f"{perturbed}{tag}")
    path = OUT / f"{name}.json"
    summ = summary(rows)
    path.write_text(json.dumps({"agent": agent, "density": density, "scenes": scenes, "arm": arm,
                                "perturbed": perturb, "overrides": overrides or {},
                                "eval_scenes": eval_scenes, "summary": summ, "rows": rows}))
    print(json.dumps(summ, indent=1))
    print("per scene:", " ".join(f"{r['seed']}:{r['outcome'][:4]}" for r in rows))
    print(f"wrote {path}")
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
        n = len(tr["f_net"])
        rows.append({"seed": int(seeds[i]), "outcome": "success", "limit": None, "steps": n,
                     "sim_time": n / 10, "wall_s": 0.0, "warnings": n_warn, "reacted": n_react,
                     "failed_reactions": count_failed_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"]),
                     "peak_f_net": float(np.max(tr["f_net"])), "peak_f_peak": float(np.max(tr["f_peak"])),
                     "lane_away": lane_away(tr["tcp_pos"], _target_y(int(seeds[i]), density)),
                     "tcp_pos": tr["tcp_pos"].tolist(), "f_net": tr["f_net"].tolist(),
                     "f_peak": tr["f_peak"].tolist()})
    lines = (Path(path) / ATTEMPTS_LOG).read_text().splitlines()
    attempts = [json.loads(line) for line in lines if line.strip()]
    discarded = [str(a.get("reason")) for a in attempts if not a.get("kept")]
    summ = {"buffer": str(path), "attempts_logged": len(attempts),
            "kept": sum(bool(a.get("kept")) for a in attempts),
            "discard_reasons": {r: discarded.count(r) for r in sorted(set(discarded))},
            "demonstrations": summary(rows)["kept"]}
    OUT.mkdir(parents=True, exist_ok=True)
    out = OUT / f"{density}_buffer.json"
    out.write_text(json.dumps({"agent": "collected", "density": density, "summary": summ, "rows": rows}))
    print(json.dumps(summ, indent=1))
    return out


LEARN_OUT = Path("outputs/operator_learnability")
ORACLE_BUFFER = Path("data/sim_cabinet_desk_oracle/demos.zarr")
OPERATOR_BUFFER = Path("data/sim_cabinet_desk_operator/demos.zarr")
LEARN_DEMOS = 110
"""The desk study's 100 training + 10 validation demonstrations."""


def learnability_commands(buffers: dict[str, Path], workers: int) -> dict[str, list[str]]:
    """The ablation study's command that trains ``wrench_tactile`` with the desk budget and seed
    on one demonstrator's buffer and measures it on ``eval_seed`` 40–49 (closed loop, modality
    influence, report): one per demonstrator, each in its own working folder."""
    cmds = {}
    for name, buf in buffers.items():
        out = LEARN_OUT / name
        cmds[name] = [sys.executable, str(ROOT / "experiments/ablation_study.py"), "scale=desk",
                      f"dataset={buf}", f"out={out}", f"results={out / 'results'}",
                      "only=train:wrench_tactile,evaluate:wrench_tactile,influence:wrench_tactile,report",
                      "first_scene=40", "n_scenes=10", "curve=false", "expert=false", "ship=false",
                      f"workers={workers}"]
    return cmds


def learnability(workers: int, which: list[str], dry_run: bool, collect_only: bool = False) -> None:
    """The learnability comparison, resumable stage by stage: the oracle's desk demonstrations
    (collected once into :data:`ORACLE_BUFFER` with the desk density, arm and the perturbation its
    earlier desk demonstrations had, ``offsets``; topped up when short), then for each
    demonstrator in ``which`` the ablation study's training, evaluation and influence of
    ``wrench_tactile`` (which keep what is finished); ``collect_only``: stop after the oracle's
    demonstrations."""
    import subprocess

    from forcediff.collect import ensure_dataset

    buffers = {"operator": OPERATOR_BUFFER, "oracle": ORACLE_BUFFER}
    cmds = learnability_commands({k: buffers[k] for k in which}, workers)
    if "oracle" in which:
        print(f"collect: {ORACLE_BUFFER} ({LEARN_DEMOS} oracle demonstrations, desk perturbation)")
        if not dry_run:
            ensure_dataset(ORACLE_BUFFER, LEARN_DEMOS, env=env_spec("desk"), agent=AGENTS["oracle"],
                           workers=workers, progress=True, perturbation=perturbation("offsets"))
    for name, cmd in ({} if collect_only else cmds).items():
        print(f"{name}: {' '.join(cmd)}")
        if not dry_run:
            subprocess.run(cmd, check=True, cwd=ROOT)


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
    ap.add_argument("--arm", choices=sorted(ARMS), default="desk",
                    help="desk: 1000 N/m TCP stiffness; paper: the simulator's 3000 N/m")
    ap.add_argument("--perturb", nargs="?", const="desk", choices=PERTURBATIONS,
                    help="execute through the desk scale's collection perturbation (desk, the "
                         "default: the overshoot past home) or with chunk offsets too (offsets)")
    ap.add_argument("--buffer", help="a replay buffer of demonstrations to measure instead of episodes")
    ap.add_argument("--tag", default="", help="appended to the result file's name")
    ap.add_argument("--out", default=str(OUT / "force_motion"))
    ap.add_argument("--learnability", nargs="*", choices=["operator", "oracle"], metavar="DEMONSTRATOR",
                    help="train and evaluate wrench_tactile on each demonstrator's desk demonstrations "
                         "(default both; hours, resumable)")
    ap.add_argument("--dry-run", action="store_true", help="with --learnability: print the commands")
    ap.add_argument("--collect-only", action="store_true",
                    help="with --learnability: only collect the oracle's demonstrations")
    a = ap.parse_args()
    if a.learnability is not None:
        learnability(a.workers, a.learnability or ["operator", "oracle"], a.dry_run, a.collect_only)
        return
    if a.heatmap:
        heatmap(a.heatmap, a.out)
        return
    if a.buffer:
        buffer_rows(a.buffer, a.density)
        return
    overrides = {k: float(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    tag = "".join(f"_{k}{v:g}" for k, v in overrides.items()) + (f"_{a.tag}" if a.tag else "")
    run(a.agent, a.density, scene_list(a.scenes), a.eval, a.workers, overrides, tag, a.arm, a.perturb)


if __name__ == "__main__":
    main()
