"""The ablation study's first two stages: ``collect`` (the demonstrations, once) and ``train``
(each policy in its fixed run dir, continued from its ``latest.pt`` after a kill; the
learning-curve policy evaluated after each quarter of its budget)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from forcediff.study.archive import archive_dir, check_archived_config
from forcediff.study.evaluation import eval_kwargs
from forcediff.study.log import Log, say
from forcediff.study.plan import (
    CURVE_POLICY,
    STOP_AFTER_EPOCH,
    curve_dir,
    curve_scenes,
    dataset_path,
    run_dir,
    study_config,
)
from forcediff.study.resume import CURVE_DIR, curve_epochs, next_stop, train_command, train_status
from forcediff.study.selection import StudyError


def collect(opts: dict, task: dict, log: Log) -> Path:
    """The demonstrations' buffer: ``dataset=`` as given (it must exist), else the task's
    ``dataset_path``, collected (or topped up) with the task's expert and env when it holds
    fewer than ``task.n_demos + task.n_val_demos`` episodes; refused (SystemExit) when the
    episodes it holds were collected by another agent or with other perturbation settings
    than the task's (:func:`forcediff.collect.collection_mismatch`)."""
    from forcediff.collect import collection_mismatch, ensure_dataset
    from forcediff.workspace.train import dataset_ready

    path = dataset_path(opts, task)
    wanted = int(task["n_demos"]) + int(task.get("n_val_demos") or 0)
    if opts["dataset"]:
        if not path.exists():
            raise SystemExit(f"dataset={path} does not exist")
        return path
    why = collection_mismatch(path, task.get("agent"), task.get("collect_perturbation"))
    if why:
        raise SystemExit(f"[ablation] collect: {path}: {why}; move it away to collect the study's "
                         f"demonstrations again, or pass dataset={path} to train on it as it is")
    if dataset_ready(path, wanted):
        say(f"collect: {path} already holds >= {wanted} demonstrations, skipped")
        return path
    desc = (
        f"forcediff.collect.ensure_dataset({str(path)!r}, n_demos={wanted}, env={task['env']}, "
        f"agent={task['agent']}, workers={task['collect_workers']}, "
        f"perturbation={task.get('collect_perturbation')})"
    )
    log.timed(
        "collect",
        desc,
        lambda: ensure_dataset(
            path,
            wanted,
            env=task["env"],
            agent=task["agent"],
            workers=task["collect_workers"],
            max_attempts=task.get("collect_max_attempts"),
            progress=True,
            perturbation=task.get("collect_perturbation"),
        ),
    )
    return path


def training_evaluation():
    """``forcediff.workspace.train_eval`` (evaluation during training) when this forcediff has it."""
    try:
        from forcediff.workspace import train_eval
    except ImportError:
        return None
    return train_eval


def curve_overrides(opts: dict, num_epochs: int) -> list[str]:
    """train.py overrides that make the trainer evaluate the learning-curve scenes every
    ``num_epochs / curve_points`` epochs (and after the last)."""
    scenes = curve_scenes(opts)
    o = [f"training.eval_every={max(1, num_epochs // opts['curve_points'])}",
         f"training.eval_scenes.first_scene={scenes.start}", f"training.eval_scenes.n_scenes={len(scenes)}",
         "training.eval_scenes.video=false"]
    if opts["max_steps"] is not None:
        o.append(f"training.eval_scenes.max_steps={opts['max_steps']}")
    return o


def evaluate_curve_point(opts: dict, env: dict, rd: Path, epoch: int, step: int, log: Log, eval_o) -> None:
    """Evaluate the run's ``latest.pt`` (after ``epoch`` epochs) on the learning-curve scenes."""
    from forcediff.workspace.evaluate import checkpoint_jobs, evaluate, recorded_scenes

    out = curve_dir(opts, epoch)
    ck = str(rd / "checkpoints" / "latest.pt")
    scenes = curve_scenes(opts)
    jobs = checkpoint_jobs([ck], out, names=[CURVE_POLICY], device=opts["device"], **eval_kwargs(eval_o)[0])
    if len(recorded_scenes(jobs[0], scenes, opts["max_steps"])) == len(scenes):
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "point.json").write_text(json.dumps({"epoch": epoch, "step": step}) + "\n")
    log.timed(
        f"curve:epoch_{epoch}",
        f"forcediff.workspace.evaluate.evaluate({ck} after epoch {epoch}, "
        f"first_scene={scenes.start}, n_scenes={len(scenes)}, out={out}, resume=True)",
        lambda: evaluate(
            jobs,
            len(scenes),
            out,
            env=env,
            workers=opts["workers"],
            envs_per_worker=opts["envs_per_worker"],
            max_steps=opts["max_steps"],
            n_videos=0,
            resume=True,
            first_scene=scenes.start,
            figures=False,
            **eval_kwargs(eval_o)[1],
        ),
    )


def train_policy(
    opts: dict,
    ablation: str,
    dataset: Path,
    num_epochs: int,
    env: dict,
    log: Log,
    train_o: list[str],
    eval_o: list[str],
) -> bool:
    """Train (or continue) one policy until done or the session's epoch limit; returns done.

    The learning-curve policy is evaluated at each curve point either by the trainer itself
    (``training.eval_every``, when this forcediff has it) or, without it, by training in pieces
    that end at the points and evaluating each piece's checkpoint."""
    rd = run_dir(opts, ablation)
    with_curve = opts["curve"] and ablation == CURVE_POLICY
    by_trainer = with_curve and training_evaluation() is not None
    extra = curve_overrides(opts, num_epochs) if by_trainer else []
    points = curve_epochs(num_epochs, opts["curve_points"]) if with_curve and not by_trainer else []
    while True:
        st = train_status(rd, num_epochs)
        if st.archived:
            try:
                check_archived_config(rd, study_config(opts), opts["results"])
            except StudyError as e:
                raise SystemExit(f"[ablation] train: {e}") from None
            say(f"train: {ablation} finished in an earlier session ({st.global_step} steps; its results are "
                f"in {archive_dir(opts['results'])}, its checkpoints are not kept), skipped")
            return True
        if st.state == "new" and with_curve and (opts["out"] / CURVE_DIR).exists():
            import shutil

            say(f"train: {ablation} starts afresh; removing its stale curve {opts['out'] / CURVE_DIR}")
            shutil.rmtree(opts["out"] / CURVE_DIR)
        if st.epoch in points:
            evaluate_curve_point(opts, env, rd, st.epoch, st.global_step, log, eval_o)
        if st.done:
            say(f"train: {ablation} is finished ({st.epoch} epochs, {st.global_step} steps), skipped")
            return True
        if st.epoch >= num_epochs:  # the final checkpoint without its summary: resume writes it
            target = num_epochs
        else:
            target = next_stop(st.epoch, num_epochs, points, opts["stop_after_epoch"])
            if target is None:
                say(
                    f"train: {ablation} stopped after epoch {st.epoch} of {num_epochs} "
                    f"({STOP_AFTER_EPOCH}={opts['stop_after_epoch']}); run again to continue"
                )
                return False
        log.run(
            f"train:{ablation}",
            train_command(sys.executable, ablation, opts["scale"], dataset, rd, st, target, train_o + extra),
        )
        after = train_status(rd, num_epochs)
        if (after.epoch, after.state) == (st.epoch, st.state):
            raise SystemExit(f"[ablation] train: {ablation} did not advance past epoch {st.epoch} ({rd})")
