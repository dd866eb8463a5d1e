"""The paper's force ablation study in one command.

    python experiments/ablation_study.py scale=smoke            # 2-core CPU, <= 30 min
    python experiments/ablation_study.py scale=paper            # 100 demos, 200 epochs, 40 scenes (GPU)
    python experiments/ablation_study.py scale=smoke n_scenes=4 out=outputs/study train.seed=1

Stages (each logged with its exact command and wall time in the report):

1. collect the demonstrations once (the training task's expert and env; skipped when the
   dataset already holds enough, or given with ``dataset=PATH``);
2. train the four policies with one Hydra multirun launched as a subprocess:
   ``python train.py -m +ablation=baseline,wrench,tactile,wrench_tactile scale=S ...``;
3. evaluate all four on the same unseen scenes: ``python eval.py 'checkpoints=[...]' ...``;
4. modality influence of every policy on real observations from the demonstrations;
5. write ``OUT/report.md`` with the outcome table, failed reactions against the paper's, the
   figures (heatmaps, outcomes, influence; PNG + PDF), the commands and the versions.

Arguments are ``key=value``: ``scale`` (smoke | paper | test), ``out``, ``n_scenes``,
``max_steps``, ``workers``, ``n_videos``, ``device``, ``dataset``, ``influence_windows``,
``skip_train`` (reuse checkpoints already in OUT/train); ``train.<key>=v`` and ``eval.<key>=v``
are passed on to train.py / eval.py.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ABLATIONS = ("baseline", "wrench", "tactile", "wrench_tactile")
PAPER_FAILED_REACTIONS = {"baseline": 412, "wrench": 17, "tactile": 72, "wrench_tactile": 22}

SCALES: dict[str, dict] = {
    # evaluation side of each training scale (conf/scale/<name>.yaml sets demos and epochs)
    "smoke": {"n_scenes": 2, "max_steps": None, "n_videos": 1, "influence_windows": 8},
    "paper": {"n_scenes": 40, "max_steps": None, "n_videos": 3, "influence_windows": 256},
    "test": {"n_scenes": 1, "max_steps": 10, "n_videos": 0, "influence_windows": 4},
}
DEFAULTS = {"scale": "smoke", "out": None, "workers": "auto", "device": "auto", "dataset": None,
            "skip_train": False}


def parse_args(argv: list[str]) -> tuple[dict, list[str], list[str]]:
    """``key=value`` arguments -> (settings, train.py overrides, eval.py overrides)."""
    opts: dict = dict(DEFAULTS)
    train_o, eval_o = [], []
    for a in argv:
        if "=" not in a:
            raise SystemExit(f"argument {a!r} is not key=value (see the docstring: {__file__})")
        k, v = a.split("=", 1)
        if k.startswith("train."):
            train_o.append(f"{k[6:]}={v}")
        elif k.startswith("eval."):
            eval_o.append(f"{k[5:]}={v}")
        elif k in DEFAULTS or k in SCALES["smoke"]:
            opts[k] = v
        else:
            raise SystemExit(f"unknown key {k!r}; known: {sorted({*DEFAULTS, *SCALES['smoke']})}, "
                             "train.<key>, eval.<key>")
    if opts["scale"] not in SCALES:
        raise SystemExit(f"scale={opts['scale']!r}: choose one of {list(SCALES)}")
    for k, v in SCALES[opts["scale"]].items():
        opts.setdefault(k, v)
    for k in ("n_scenes", "n_videos", "influence_windows"):
        opts[k] = int(opts[k])
    if opts["max_steps"] in ("null", "None", ""):
        opts["max_steps"] = None
    elif opts["max_steps"] is not None:
        opts["max_steps"] = int(opts["max_steps"])
    opts["skip_train"] = str(opts["skip_train"]).lower() in ("1", "true", "yes")
    opts["out"] = Path(opts["out"] or f"outputs/ablation_{opts['scale']}").resolve()
    return opts, train_o, eval_o


class Log:
    """Stage timings and the exact commands, kept for the report."""

    def __init__(self, out: Path):
        self.out, self.stages, self.commands = out, [], []

    def run(self, name: str, cmd: list[str]) -> None:
        self.commands.append(shlex.join(cmd))
        print(f"\n[ablation] {name}: {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "disabled"))
        r = subprocess.run(cmd, cwd=ROOT, env=env)
        self.stages.append({"stage": name, "wall_s": round(time.perf_counter() - t0, 1), "rc": r.returncode})
        if r.returncode != 0:
            self.save()
            raise SystemExit(f"[ablation] stage '{name}' failed (exit {r.returncode}); see the output above")

    def timed(self, name: str, description: str, fn):
        self.commands.append(f"# in-process: {description}")
        print(f"\n[ablation] {name}: {description}", flush=True)
        t0 = time.perf_counter()
        res = fn()
        self.stages.append({"stage": name, "wall_s": round(time.perf_counter() - t0, 1), "rc": 0})
        return res

    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "commands.txt").write_text("\n".join(self.commands) + "\n")
        (self.out / "timings.json").write_text(json.dumps(self.stages, indent=2) + "\n")


def training_task(scale: str, train_o: list[str]):
    """The training config's task block (dataset path, demos, env, expert) for this scale."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import forcediff.workspace.config  # noqa: F401  (registers the training schema)

    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        cfg = compose("config", overrides=["+ablation=baseline", f"scale={scale}", *train_o])
    return OmegaConf.to_container(cfg.task, resolve=True)


def collect(opts: dict, train_o: list[str], log: Log) -> Path:
    from forcediff.collect import ensure_dataset

    if opts["dataset"]:
        path = Path(opts["dataset"]).resolve()
        if not path.exists():
            raise SystemExit(f"dataset={path} does not exist")
        log.commands.append(f"# dataset given: {path}")
        return path
    task = training_task(opts["scale"], train_o)
    path = Path(task["dataset_path"])
    path = path if path.is_absolute() else (Path.cwd() / path).resolve()
    desc = (f"forcediff.collect.ensure_dataset({str(path)!r}, n_demos={task['n_demos']}, env={task['env']}, "
            f"agent={task['agent']}, workers={task['collect_workers']})")
    log.timed("collect", desc, lambda: ensure_dataset(path, task["n_demos"], env=task["env"],
                                                      agent=task["agent"], workers=task["collect_workers"],
                                                      progress=True))
    return path


def find_checkpoints(train_dir: Path) -> dict[str, Path]:
    """{ablation name: latest.pt} from the multirun's job folders (names from the stored masks)."""
    from forcediff.workspace.evaluate import checkpoint_info

    found = {}
    for ck in sorted(train_dir.glob("*/checkpoints/latest.pt")):
        found[checkpoint_info(ck)["policy"]] = ck
    missing = [a for a in ABLATIONS if a not in found]
    if missing:
        raise SystemExit(f"[ablation] no checkpoint for {missing} under {train_dir}")
    return found


def influence(opts: dict, dataset: Path, checkpoints: dict[str, Path]) -> dict:
    import torch

    from forcediff import load_policy
    from forcediff.analysis.influence import modality_influence, observation_windows
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workspace.evaluate import resolve_device

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    buf = ReplayBuffer.open(dataset, mode="r")
    try:
        obs = observation_windows(buf, opts["influence_windows"], seed=0)
    finally:
        buf.close()
    reports = {}
    for name, ck in checkpoints.items():
        policy = load_policy(ck, device=resolve_device(opts["device"]))
        reports[name] = modality_influence(policy, obs, name=name, batch_size=16)
    return reports


def versions() -> dict:
    import mujoco
    import numpy
    import torch

    import forcediff

    def git(*a):
        try:
            r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=10)
            return r.stdout.strip()
        except Exception:  # noqa: BLE001
            return ""

    return {"forcediff": forcediff.__version__, "git_commit": git("rev-parse", "HEAD"),
            "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
            "python": platform.python_version(), "torch": torch.__version__, "mujoco": mujoco.__version__,
            "numpy": numpy.__version__, "platform": platform.platform(), "cpus": os.cpu_count(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def write_report(opts: dict, log: Log, eval_dir: Path, checkpoints: dict, reports: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from forcediff.analysis.influence import influence_markdown, plot_influence
    from forcediff.analysis.records import read_summary

    out = opts["out"]
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for stem in ("heatmaps", "outcomes"):
        for ext in (".png", ".pdf"):
            src = eval_dir / f"{stem}{ext}"
            if src.exists():
                (fig_dir / src.name).write_bytes(src.read_bytes())
    plt.close(plot_influence(reports, fig_dir / "influence"))
    (out / "influence.json").write_text(json.dumps({k: r.to_dict() for k, r in reports.items()}, indent=2))
    summaries = {a: read_summary(eval_dir / a) for a in ABLATIONS}
    vers = versions()
    (out / "versions.json").write_text(json.dumps(vers, indent=2) + "\n")
    log.save()
    fr = "\n".join(f"| {a} | {summaries[a]['failed_reactions']} | {summaries[a]['n']} | "
                   f"{PAPER_FAILED_REACTIONS[a]} (40) |" for a in ABLATIONS)
    stages = "\n".join(f"| {s['stage']} | {s['wall_s']:.0f} |" for s in log.stages)
    cut = (f"Episodes were cut at max_steps = {opts['max_steps']} (cut timeouts are not 120 s timeouts)."
           if opts["max_steps"] else "Episodes ran to the task's 120 s timeout.")
    md = f"""# Force ablation study — scale `{opts['scale']}`

{opts['n_scenes']} unseen evaluation scenes per policy (the same scenes for every policy);
{cut} Policies, checkpoints: {", ".join(f"`{a}`: `{checkpoints[a]}`" for a in ABLATIONS)}.

## Outcomes (paper Fig. 6)

{(eval_dir / "table.md").read_text()}
![outcomes](figures/outcomes.png)

## Force–motion heatmaps (paper Fig. 7)

![heatmaps](figures/heatmaps.png)

| policy | failed reactions | episodes | paper |
|---|---|---|---|
{fr}

## Modality influence (beyond the paper)

{influence_markdown(reports)}
![influence](figures/influence.png)

## Exact commands

```bash
{chr(10).join(log.commands)}
```

| stage | wall time (s) |
|---|---|
{stages}

## Versions

```json
{json.dumps(vers, indent=2)}
```
"""
    path = out / "report.md"
    path.write_text(md)
    return path


def main(argv: list[str]) -> Path:
    opts, train_o, eval_o = parse_args(argv)
    out: Path = opts["out"]
    out.mkdir(parents=True, exist_ok=True)
    log = Log(out)
    t0 = time.perf_counter()
    log.commands.append(f"# study: {shlex.join([sys.executable, __file__, *argv])}")
    dataset = collect(opts, train_o, log)
    train_dir = out / "train"
    if not opts["skip_train"]:
        log.run("train", [sys.executable, "train.py", "-m", f"+ablation={','.join(ABLATIONS)}",
                          f"scale={opts['scale']}", f"task.dataset_path={dataset}",
                          f"hydra.sweep.dir={train_dir}", *train_o])
    checkpoints = find_checkpoints(train_dir)
    eval_dir = out / "eval"
    cks = ",".join(str(checkpoints[a]) for a in ABLATIONS)
    log.run("evaluate", [sys.executable, "eval.py", f"checkpoints=[{cks}]", f"n_scenes={opts['n_scenes']}",
                         f"out={eval_dir}", f"workers={opts['workers']}", f"n_videos={opts['n_videos']}",
                         f"device={opts['device']}",
                         f"max_steps={'null' if opts['max_steps'] is None else opts['max_steps']}", *eval_o])
    reports = log.timed("influence", f"forcediff.analysis.influence.modality_influence on "
                        f"{opts['influence_windows']} windows of {dataset}",
                        lambda: influence(opts, dataset, checkpoints))
    log.stages.append({"stage": "total", "wall_s": round(time.perf_counter() - t0, 1), "rc": 0})
    path = write_report(opts, log, eval_dir, checkpoints, reports)
    print(f"\n[ablation] report: {path}  (total {time.perf_counter() - t0:.0f} s)", flush=True)
    return path


if __name__ == "__main__":
    main(sys.argv[1:])
