"""Resume logic of the studies (:mod:`forcediff.study.ablation`, :mod:`forcediff.study.beyond`):
what is finished, what is half done and the command line that continues it. Pure functions of
the files on disk, so a killed study picks up where it stopped, in this session or the next.

Working folder layout (``OUT`` = ``outputs/ablation_<scale>``)::

    OUT/train/<ablation>/           one fixed run dir per policy (checkpoints/latest.pt, summary.json)
    OUT/curve/epoch_<NNNN>/         the learning-curve policy evaluated after epoch NNNN
    OUT/eval/<policy or expert>/    the evaluation records (episodes/*.npz, videos/)
    OUT/timings.json, commands.txt  every stage run so far (all sessions)
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from forcediff.study.selection import StudyError

TRAIN_DIR, CURVE_DIR, EVAL_DIR = "train", "curve", "eval"
"""Folders of the working folder ``OUT`` (see the layout above)."""


# ----------------------------------------------------------------------------- training
@dataclass(frozen=True)
class TrainStatus:
    """State of one policy's run dir: ``new`` (no checkpoint), ``partial`` (a ``latest.pt``
    after ``epoch`` < ``num_epochs`` epochs, or the final one without its ``summary.json``),
    ``done``, or ``archived``: finished in an earlier session, restored from the results'
    archive with its ``summary.json`` but without checkpoints
    (:mod:`forcediff.study.archive`). ``global_step`` is the checkpoint's optimiser
    step (the summary's for an archived run)."""

    state: str
    epoch: int
    num_epochs: int
    global_step: int = 0

    @property
    def done(self) -> bool:
        """Training is finished (``done`` or ``archived``)."""
        return self.state in ("done", "archived")

    @property
    def archived(self) -> bool:
        """Finished, but its checkpoints are not on this machine."""
        return self.state == "archived"


def checkpoint_progress(path: Path) -> dict:
    """``progress`` of a training checkpoint (epoch, global_step, ...), memory-mapped: the
    weights are not read."""
    import torch

    from forcediff.workspace.checkpoint import FORMAT, CheckpointError

    try:
        data = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # noqa: BLE001 - truncated or foreign file
        raise CheckpointError(f"checkpoint {path} cannot be read: {type(e).__name__}: {e}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT or "progress" not in data:
        raise CheckpointError(f"{path} is not a forcediff training checkpoint with progress")
    return dict(data["progress"])


def train_status(run_dir: Path, num_epochs: int) -> TrainStatus:
    """Where the run in ``run_dir`` stands, from its ``checkpoints/latest.pt`` and ``summary.json``."""
    from forcediff.workspace.train import CHECKPOINT_DIR, LATEST, SUMMARY  # (torch: imported when used)

    latest = Path(run_dir) / CHECKPOINT_DIR / LATEST
    summary = Path(run_dir) / SUMMARY
    if not latest.is_file():
        if summary.is_file():   # restored from the archive: finished when its summary says so
            s = json.loads(summary.read_text())
            step, per_epoch = int(s.get("global_step", -1)), int(s.get("steps_per_epoch") or 0)
            if int(s.get("epochs", -1)) == num_epochs and per_epoch > 0 and step >= num_epochs * per_epoch:
                return TrainStatus("archived", num_epochs, num_epochs, step)
        return TrainStatus("new", 0, num_epochs)
    prog = checkpoint_progress(latest)
    epoch, step = int(prog["epoch"]), int(prog["global_step"])
    finished = False
    if epoch >= num_epochs and summary.is_file():
        s = json.loads(summary.read_text())
        finished = int(s.get("global_step", -1)) == step
    return TrainStatus("done" if finished else "partial", epoch, num_epochs, step)


def curve_epochs(num_epochs: int, points: int = 4) -> list[int]:
    """Epochs after which the learning curve is evaluated: every ``1/points`` of the budget
    (rounded up, duplicates dropped), the last one the final epoch. 8 epochs -> [2, 4, 6, 8]."""
    if points < 1 or num_epochs < 1:
        raise StudyError(f"learning curve: need points >= 1 and num_epochs >= 1, got {points}, {num_epochs}")
    return sorted({math.ceil(num_epochs * k / points) for k in range(1, points + 1)})


def next_stop(
    epoch: int, num_epochs: int, curve: list[int] | None = None, limit: int | None = None
) -> int | None:
    """The epoch the next training piece should end after: the next learning-curve point after
    ``epoch``, else ``num_epochs``, never past ``limit`` (the caller's ``stop_after_epoch``).
    None when there is nothing to train within the limit."""
    ends = [e for e in (curve or []) if e > epoch] + [num_epochs]
    target = min(ends)
    if limit is not None:
        target = min(target, int(limit))
    return target if target > epoch else None


def train_command(
    python: str,
    ablation: str,
    scale: str,
    dataset: Path,
    run_dir: Path,
    status: TrainStatus,
    stop_after_epoch: int | None,
    overrides: list[str],
) -> list[str]:
    """The ``train.py`` command line that starts (``new``) or continues (``partial``) the run,
    ending after epoch ``stop_after_epoch`` when that is before the last."""
    cmd = [
        python,
        "train.py",
        f"+ablation={ablation}",
        f"scale={scale}",
        f"task.dataset_path={dataset}",
        f"run_dir={run_dir}",
    ]
    if status.state == "partial":
        cmd.append("resume=true")
    if stop_after_epoch is not None and stop_after_epoch < status.num_epochs:
        cmd.append(f"training.stop_after_epoch={stop_after_epoch}")
    return cmd + list(overrides)


def run_facts(run_dir: Path, status: TrainStatus) -> dict:
    """Facts of a run for the report: epochs, steps, the measured seconds per step (mean epoch
    time of the last training piece over its steps per epoch), losses."""
    facts = {
        "state": status.state,
        "epoch": status.epoch,
        "num_epochs": status.num_epochs,
        "global_step": status.global_step,
        "run_dir": str(run_dir),
    }
    from forcediff.workspace.train import SUMMARY

    summary = Path(run_dir) / SUMMARY
    if summary.is_file():
        s = json.loads(summary.read_text())
        hist = [h for h in s.get("history", []) if "epoch_time_s" in h]
        spe = int(s.get("steps_per_epoch") or 0)
        if hist and spe:
            facts["step_time_s"] = sum(h["epoch_time_s"] for h in hist) / (len(hist) * spe)
        facts.update(
            {
                "steps_per_epoch": spe,
                "best_val_loss": s.get("best_val_loss"),
                "final_val_loss": s.get("final_val_loss"),
                "final_train_loss": s.get("final_train_loss"),
                "weights_digest": (s.get("rank_weight_digests") or [None])[0],
                "training_wall_s": s.get("training_wall_s"),
            }
        )
    facts["logged_epoch_s"] = logged_epoch_seconds(run_dir)
    encoders = run_encoders(run_dir)
    if encoders is not None:
        facts["encoders"] = encoders
    return facts


ENCODER_KEYS: tuple[str, ...] = ("camera_pretrained", "freeze_camera", "tactile_pretrained", "freeze_tactile")
"""The policy keys that say which weights a run's encoders started from and whether they trained."""


def run_config_section(run_dir: Path, section: str) -> dict | None:
    """The ``section`` block (e.g. ``policy``, ``task``) of the run's resolved ``config.yaml``
    as written by train.py ({} where the block is absent); None without a config."""
    import yaml

    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        return None
    block = (yaml.safe_load(path.read_text()) or {}).get(section)
    return block if isinstance(block, dict) else {}


def run_encoders(run_dir: Path) -> dict | None:
    """{key: value} of :data:`ENCODER_KEYS` in the run's ``config.yaml`` (False where a key is
    absent: a run made before the key existed); None without a config."""
    policy = run_config_section(run_dir, "policy")
    return None if policy is None else {k: policy.get(k, False) for k in ENCODER_KEYS}


def logged_epoch_seconds(run_dir: Path) -> float | None:
    """Sum of the epoch times (s) the run's ``train.log`` holds, the last line of each epoch
    number counted once (the log is appended by every call, a killed one's finished epochs
    included); None without a log or epoch lines."""
    log = Path(run_dir) / "train.log"
    if not log.is_file():
        return None
    times = {}
    for m in re.finditer(r" - epoch=(\d+) .*?epoch_time_s=([0-9.eE+-]+)", log.read_text()):
        times[int(m.group(1))] = float(m.group(2))
    return float(sum(times.values())) if times else None


def run_started_s(run_dir: Path) -> float | None:
    """When the run in ``run_dir`` first started (s since the epoch), read from the first line
    of its ``train.log`` (logging's local-time stamp ``[YYYY-MM-DD HH:MM:SS,mmm]``); None
    without a log."""
    import time

    log = Path(run_dir) / "train.log"
    if not log.is_file():
        return None
    with open(log) as f:
        first = f.readline()
    try:
        return time.mktime(time.strptime(first[1:20], "%Y-%m-%d %H:%M:%S"))
    except ValueError:
        return None


def training_wall_s(stages: list[dict], name: str, started_s: float | None) -> float:
    """Wall seconds the study's ``train:<name>`` stages spent on the run that started at
    ``started_s`` (s since the epoch): the stages that ended after it started (``when``: the
    stage's end, UTC, to the minute). Stages of an earlier run with the same name that was
    removed and trained again do not count; with ``started_s`` None every stage counts."""
    import calendar
    import time

    def ended(s):
        return calendar.timegm(time.strptime(s["when"], "%Y-%m-%d %H:%M")) + 60 if s.get("when") else math.inf

    return float(sum(s.get("wall_s", 0.0) for s in stages if s["stage"] == f"train:{name}"
                     and (started_s is None or ended(s) >= started_s)))
