"""The ablation study's ``report`` stage: ``RESULTS/`` (report.md, summaries.json, table.csv,
episodes.csv, learning_curve.csv, figures/) from whatever is finished so far."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path

from forcediff.analysis.study_report import EXPERT, demonstrator_row
from forcediff.study.evaluation import reference_agents
from forcediff.study.influence import read_influence
from forcediff.study.log import Log
from forcediff.study.plan import (
    ABLATION_PROGRAM,
    ABLATIONS,
    CURVE_POLICY,
    ROOT,
    curve_dir,
    curve_scenes,
    run_dir,
    scaling_command,
    scaling_folders,
    shown_path,
)
from forcediff.study.resume import (
    EVAL_DIR,
    curve_epochs,
    run_facts,
    run_started_s,
    train_status,
    training_wall_s,
)
from forcediff.study.training import training_evaluation


def versions() -> dict:
    """The software and machine of this call (forcediff, its git commit, torch, MuJoCo, ...)."""
    import mujoco
    import numpy
    import torch

    from forcediff.version import __version__

    def git(*a):
        try:
            r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=10)
            return r.stdout.strip()
        except Exception:  # noqa: BLE001
            return ""

    return {
        "forcediff": __version__,
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def demonstrations(cfg, dataset: Path):
    """Traces and statistics of the training demonstrations (the episodes train.py trains on)."""
    from forcediff.analysis.demonstrations import demonstration_stats, demonstration_traces
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workspace.config import validate_config
    from forcediff.workspace.train import select_episodes, split_train_val

    if not dataset.exists():
        return None, None
    c = validate_config(cfg)
    buf = ReplayBuffer.open(dataset, mode="r")
    try:
        train_eps, _ = split_train_val(select_episodes(buf, c), c)
        traces = demonstration_traces(buf, train_eps)
    finally:
        buf.close()
    return traces, demonstration_stats(traces)


def curve_rows(opts: dict, num_epochs: int) -> tuple[list[dict], list[int]]:
    """Rows of the evaluated learning-curve points, from the pieces' evaluations
    (``OUT/curve/epoch_NNNN/``) and the trainer's own (``<run>/eval_during_training.csv`` and
    ``<run>/eval/epoch_NNNN/``), and the planned epochs without any."""
    from forcediff.analysis.learning_curve import curve_row
    from forcediff.analysis.records import read_records, summarize

    scenes = curve_scenes(opts)

    def records(d: Path) -> list:
        return [r for r in read_records(d) if r.index in scenes] if (d / "episodes").is_dir() else []

    found: dict[int, tuple[int, list]] = {}
    for e in curve_epochs(num_epochs, opts["curve_points"]):
        d = curve_dir(opts, e)
        if records(d):
            found[e] = (json.loads((d / "point.json").read_text())["step"], records(d))
    te = training_evaluation()
    if te is not None:
        rd = run_dir(opts, CURVE_POLICY)
        for row in te.read_rows(rd / te.EVAL_CSV):
            e = int(row["epoch"])
            if e not in found and records(te.epoch_dir(rd, e)):
                found[e] = (int(row["step"]), records(te.epoch_dir(rd, e)))
    rows = [curve_row(e, step, summarize(recs, CURVE_POLICY), scenes=f"{scenes.start}..{scenes.stop - 1}")
            for e, (step, recs) in sorted(found.items())]
    return rows, [e for e in curve_epochs(num_epochs, opts["curve_points"]) if e not in found]


def run_wall_s(facts: dict, stages_s: float) -> float:
    """A run's training wall (s): what train.py recorded over all its calls
    (``training_wall_s``), else the study's recorded ``train:`` stages, but never less than the
    epochs its ``train.log`` timed (a stage killed mid-run is not recorded, its epochs are)."""
    if facts.get("training_wall_s") is not None:
        return float(facts["training_wall_s"])
    return max(stages_s, facts.get("logged_epoch_s") or 0.0)


def earlier_study(opts: dict):
    """(the earlier study named by ``earlier_results``, read back, or None; the folder's name
    when it is named but absent)."""
    from forcediff.analysis.study_comparison import EarlierStudy

    if not opts.get("earlier_results"):
        return None, None
    folder = Path(opts["earlier_results"])
    folder = folder if folder.is_absolute() else ROOT / folder
    if not (folder / "summaries.json").is_file():
        return None, str(opts["earlier_results"])
    return EarlierStudy.read(folder, label=str(opts["earlier_results"])), None


def report(opts: dict, cfg, dataset: Path, num_epochs: int, log: Log, argv: list[str]) -> Path:
    """Write ``RESULTS/`` from the records, runs, curve, demonstrations, influence and log
    found so far (:func:`forcediff.analysis.study_report.write_study_report`)."""
    from omegaconf import OmegaConf

    from forcediff.analysis.records import read_records
    from forcediff.analysis.study_report import StudyResults, write_study_report

    scenes = list(range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"]))
    task = OmegaConf.to_container(cfg.task, resolve=True)
    references = tuple(reference_agents(opts, task))
    records = {}
    for name in (*ABLATIONS, *references):
        d = opts["out"] / EVAL_DIR / name
        if (d / "episodes").is_dir():
            records[name] = [r for r in read_records(d) if r.index in set(scenes)]
    training = {}
    for a in ABLATIONS:
        rd = run_dir(opts, a)
        st = train_status(rd, num_epochs)
        if st.state != "new":
            training[a] = run_facts(rd, st)
            stages_s = training_wall_s(log.stages, a, run_started_s(rd))
            training[a]["wall_time_s"] = run_wall_s(training[a], stages_s)
    rows, missing = curve_rows(opts, num_epochs) if opts["curve"] else ([], [])
    traces, stats = demonstrations(cfg, dataset)
    notes = [f"Settings: `conf/scale/{opts['scale']}.yaml` (its comments name every departure from the "
             f"paper); training budget {num_epochs} epochs, the same for every policy."]
    if opts["curve"]:
        cs = curve_scenes(opts)
        notes.append(f"Learning curve: `{CURVE_POLICY}` after each of {opts['curve_points']} parts of its "
                     f"budget, on `eval_seed` indices {cs.start}–{cs.stop - 1}.")
    earlier, earlier_missing = earlier_study(opts)
    if opts.get("demos") is not None:
        notes.append(f"A data-scaling point: `baseline` and `wrench_tactile` trained on {opts['demos']} "
                     f"demonstrations, everything else as the study at `scale={opts['scale']}`.")
    res = StudyResults(
        scale=opts["scale"],
        command=f"{ABLATION_PROGRAM} scale={opts['scale']}" + (
            f" demos={opts['demos']}" if opts.get("demos") is not None else ""),
        scenes=scenes,
        records=records,
        max_steps=opts["max_steps"],
        curve_policy=CURVE_POLICY,
        curve_rows=rows,
        curve_missing=missing if rows else [],
        demo_traces=traces,
        demo_stats=stats,
        training=training,
        influence=read_influence(opts),
        stages=log.stages,
        commands=log.commands,
        versions=versions(),
        notes=notes,
        references=references,
        demonstrator=demonstrator_row(task["agent"]) if task.get("agent") else EXPERT,
        earlier=earlier,
        earlier_missing=earlier_missing,
        scaling=scaling_points(opts, task),
        base_demos=int(task["n_demos"]),
    )
    return write_study_report(opts["results"], res)


def scaling_points(opts: dict, task: dict) -> list:
    """The data-scaling points of ``opts["scaling"]`` (:class:`ScalingPoint`), each read back
    from its results folder when it has run."""
    from forcediff.analysis.study_comparison import EarlierStudy, ScalingPoint

    points = []
    for n in opts.get("scaling") or []:
        folders = scaling_folders(opts["scale"], n, task["dataset_path"])
        folder = folders["results"] or folders["out"]
        shown = shown_path(folder)
        study = EarlierStudy.read(folder, label=shown) if (folder / "summaries.json").is_file() else None
        points.append(ScalingPoint(n, shown, scaling_command(opts["scale"], n), study))
    return points
