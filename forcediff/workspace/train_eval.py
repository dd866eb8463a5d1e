"""Closed-loop evaluation during training (``training.eval_every``, ``training.eval_scenes``).

Every ``eval_every`` epochs (and after the last one) the policy being trained — its EMA copy
when EMA is on, as for validation — is rolled out on the held-out evaluation scenes
``eval_seed(first_scene .. first_scene + n_scenes - 1)`` through the evaluation driver
(:func:`forcediff.workspace.evaluate.evaluate`, the same episode loop, records and summary as
``eval.py``), in the training process. Each evaluation leaves::

    RUN/eval/epoch_0004/summary.json, episodes/*.npz, videos/episode_0000.mp4 (first scene)
    RUN/eval_during_training.csv      one row per evaluation (the learning curve)

and, when wandb logging is on (offline or online), ``eval/*`` scalars and the first scene's
mp4 as ``eval/video`` (``wandb.Video``) at the training step of the evaluation.

Resume: rows of epochs after the checkpoint resumed from are dropped before training goes
on (they are evaluated again), so a resumed run's CSV has exactly one row per evaluation.
The evaluation draws its sampling noise from its own generator and restores every global
RNG afterwards, so turning it on does not change the trained weights.
"""

from __future__ import annotations

import csv
import functools
import math
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from forcediff.atomic import atomic_path

EVAL_DIR = "eval"
"""Run-directory subfolder with one evaluation folder per evaluated epoch."""
EVAL_CSV = "eval_during_training.csv"
"""Run-directory file with one row per evaluation."""
CSV_COLUMNS: tuple[str, ...] = (
    "epoch", "step", "n", "success_rate", "excessive_force_rate", "timeout_rate", "fault_rate",
    "success", "timeout", "excessive_force", "fault", "truncated", "success_time_mean_s",
    "failed_reactions", "max_net_force_n", "max_peak_force_n", "wall_time_s", "video")
"""CSV columns: epoch (1-based, completed epochs), optimiser step, scenes, outcome rates
(fractions of ``n``) and counts, mean success time (s), failed reactions, the largest net
and peak-taxel force seen in any episode (N), evaluation wall time (s), the video's path
relative to the run directory (empty when none)."""
WANDB_SCALARS: tuple[str, ...] = (
    "success_rate", "excessive_force_rate", "timeout_rate", "fault_rate", "success_time_mean_s",
    "failed_reactions", "max_net_force_n", "max_peak_force_n", "wall_time_s")
"""Columns also logged to wandb, as ``eval/<name>``."""


def epoch_dir(run_dir: Path, epoch: int) -> Path:
    """The evaluation folder of epoch ``epoch`` (1-based)."""
    return Path(run_dir) / EVAL_DIR / f"epoch_{epoch:04d}"


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of an evaluation CSV (empty when the file does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[Mapping[str, Any]]) -> None:
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})


def _finite(x: float) -> float | str:
    return x if isinstance(x, (int, float)) and math.isfinite(x) else ""


class TrainingEvaluator:
    """Runs and records the evaluations of one training run (rank 0 only).

    Args:
        run_dir: the training run directory.
        env: environment ``_target_`` block (the task's) the rollouts run in.
        every: evaluate after every ``every`` epochs (and after the last); ``None`` = never.
        first_scene, n_scenes: evaluation scene indices (seeds ``eval_seed(i)``).
        max_steps: step limit per episode (``None`` = the task's 120 s).
        video: record the first scene of every evaluation as an mp4.
        seed: base seed of the policy's sampling noise (scene ``s`` uses ``seed + eval_seed(s)``).
    """

    def __init__(self, run_dir: Path, env: Mapping[str, Any], every: int | None, first_scene: int = 0,
                 n_scenes: int = 10, max_steps: int | None = None, video: bool = True, seed: int = 0):
        self.run_dir = Path(run_dir)
        self.env = dict(env)
        self.every = every
        self.first_scene, self.n_scenes = int(first_scene), int(n_scenes)
        self.max_steps = max_steps
        self.video = bool(video)
        self.seed = int(seed)
        self.csv_path = self.run_dir / EVAL_CSV

    @property
    def enabled(self) -> bool:
        return self.every is not None

    def due(self, epoch: int, last_epoch: bool) -> bool:
        """Whether to evaluate after ``epoch`` (1-based) completed epochs."""
        return self.enabled and (epoch % int(self.every) == 0 or last_epoch)

    def start(self, epoch0: int) -> None:
        """Keep only the rows of epochs <= ``epoch0`` (the epoch training starts after): a
        fresh run starts an empty CSV, a resumed one drops what it will evaluate again."""
        if not self.enabled:
            return
        rows = [r for r in read_rows(self.csv_path) if int(r["epoch"]) <= epoch0]
        self.csv_path.parent.mkdir(parents=True, exist_ok=True)
        _write_rows(self.csv_path, rows)

    def run(self, policy: torch.nn.Module, epoch: int, step: int, device: torch.device) -> dict[str, Any]:
        """Roll ``policy`` out on the scenes, append the CSV row and return it (the ``video``
        entry is the mp4's path relative to the run directory, or empty)."""
        from forcediff.agents import PolicyAgent
        from forcediff.analysis.records import read_records
        from forcediff.modalities import ablation_name
        from forcediff.workspace.checkpoint import rng_state, set_rng_state
        from forcediff.workspace.evaluate import PolicyJob, evaluate

        out = epoch_dir(self.run_dir, epoch)
        mods = dict(getattr(policy, "modalities", {}))
        name = ablation_name(mods) if mods else "policy"
        agent = functools.partial(PolicyAgent, policy, device=str(device), seed=self.seed)
        job = PolicyJob(name, out, agent, {"checkpoint": f"training epoch {epoch}", "modalities": mods,
                                            "epoch": epoch})
        was_training, threads, rngs = policy.training, torch.get_num_threads(), rng_state()
        t0 = time.perf_counter()
        try:
            summary = evaluate([job], self.n_scenes, out, env=self.env, workers=1,
                               max_steps=self.max_steps, n_videos=1 if self.video else 0,
                               progress=False, first_scene=self.first_scene, figures=False)[name]
        finally:
            policy.train(was_training)
            torch.set_num_threads(threads)
            set_rng_state(rngs)
        records = read_records(out)
        n = int(summary["n"])
        video = out / "videos" / f"episode_{self.first_scene:04d}.mp4"
        row = {
            "epoch": epoch, "step": step, "n": n,
            "success_rate": summary["success"] / n,
            "excessive_force_rate": summary["excessive_force"] / n,
            "timeout_rate": summary["timeout"] / n,
            "fault_rate": summary["fault"] / n,
            "success": summary["success"], "timeout": summary["timeout"],
            "excessive_force": summary["excessive_force"], "fault": summary["fault"],
            "truncated": summary["truncated"],
            "success_time_mean_s": _finite(summary["success_time_mean"]),
            "failed_reactions": summary["failed_reactions"],
            "max_net_force_n": float(max(np.max(r.f_net) for r in records)),
            "max_peak_force_n": float(max(np.max(r.f_peak) for r in records)),
            "wall_time_s": time.perf_counter() - t0,
            "video": str(video.relative_to(self.run_dir)) if video.is_file() else "",
        }
        _write_rows(self.csv_path, read_rows(self.csv_path) + [row])
        return row

    def wandb_payload(self, row: Mapping[str, Any]) -> dict[str, Any]:
        """``eval/*`` scalars of a row, plus ``eval/video`` (a ``wandb.Video``) when it has one."""
        data: dict[str, Any] = {f"eval/{k}": float(row[k]) for k in WANDB_SCALARS if row[k] != ""}
        if row.get("video"):
            import wandb

            data["eval/video"] = wandb.Video(str(self.run_dir / row["video"]), format="mp4",
                                             caption=f"epoch {row['epoch']}, scene {self.first_scene}")
        return data
