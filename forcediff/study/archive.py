"""The study's archive: what a finished stage leaves in the results folder so that the study
goes on from it on another machine, where the working folder (checkpoints, videos) is gone.

The working folder ``OUT`` (``outputs/ablation_<scale>``) holds gigabytes of checkpoints and
is not kept in git; the results folder ``RESULTS`` (``results/<scale>``) is. Everything the
report needs that cannot be recomputed without a checkpoint is small and final once written,
and is mirrored into ``RESULTS/archive/`` with the same relative paths as in ``OUT``::

    archive/train/<ablation>/summary.json, config.yaml     a finished run (no checkpoints)
    archive/train/<ablation>/eval_during_training.csv      its learning-curve points
    archive/train/<ablation>/eval/epoch_NNNN/episodes/     ... and their episode records
    archive/curve/epoch_NNNN/                              the piecewise learning curve
    archive/eval/<policy or expert>/episodes/, summary.json  evaluation records
    archive/influence/<ablation>.json                      modality influence
    archive/timings.json, commands.txt                     every stage run so far

:func:`save` copies them from ``OUT`` after each stage (an episode record is final once it is
written, so a half-done evaluation keeps its episodes); :func:`restore` copies back what
``OUT`` lacks at the start of a study call. A restored run has its ``summary.json`` but no
``latest.pt``: :func:`forcediff.study.resume.train_status` calls it ``archived``, the study
skips its training and, when all its scenes are recorded, its evaluation. An archived run
whose training settings differ from the study's is refused (:func:`check_archived_config`), so
results of another configuration never mix into a report.
"""

from __future__ import annotations

import filecmp
import shutil
from pathlib import Path
from typing import Iterator

from forcediff.study.plan import ABLATIONS, run_dir
from forcediff.study.resume import train_status
from forcediff.study.selection import StudyError

ARCHIVE_DIR = "archive"
RUN_FILES: tuple[str, ...] = ("summary.json", "config.yaml", "eval_during_training.csv")
"""Files of a finished run dir kept in the archive (besides its ``eval/epoch_*/`` records)."""
RECORD_FILES: tuple[str, ...] = ("summary.json", "point.json")
"""Files of an evaluation folder kept beside its ``episodes/*.npz`` (videos are not)."""
LOG_FILES: tuple[str, ...] = ("timings.json", "commands.txt")
SETTINGS_IGNORED: tuple[str, ...] = (
    "modalities", "policy.modalities", "run_dir", "task.dataset_path", "training.eval_every",
    "training.eval_scenes", "training.stop_after_epoch", "logging", "resume",
)
"""Config keys that may differ between an archived run and the study's config (the ablation's
masks, paths, evaluation-during-training settings and session limits); every other key must
match."""


def archive_dir(results: Path) -> Path:
    """``RESULTS/archive``."""
    return Path(results) / ARCHIVE_DIR


def _record_folder_files(d: Path) -> Iterator[Path]:
    """The kept files of one evaluation folder: ``episodes/*.npz`` and :data:`RECORD_FILES`."""
    if (d / "episodes").is_dir():
        yield from sorted((d / "episodes").glob("*.npz"))
    for name in RECORD_FILES:
        if (d / name).is_file():
            yield d / name


def finished_files(out: Path, finished_runs: list[str]) -> Iterator[Path]:
    """Every file under ``out`` the archive keeps, given the ablations whose training is done."""
    out = Path(out)
    for a in finished_runs:
        rd = out / "train" / a
        for name in RUN_FILES:
            if (rd / name).is_file():
                yield rd / name
        for d in sorted((rd / "eval").glob("epoch_*")):
            yield from _record_folder_files(d)
    for parent in ("curve", "eval"):
        for d in sorted((out / parent).glob("*")):
            if d.is_dir():
                yield from _record_folder_files(d)
    if (out / "influence").is_dir():
        yield from sorted((out / "influence").glob("*.json"))
    for name in LOG_FILES:
        if (out / name).is_file():
            yield out / name


def records_complete(folder: Path, scenes) -> bool:
    """Whether the evaluation ``folder`` holds an episode record of every scene index in
    ``scenes``: what a run restored without its checkpoint can still count as evaluated."""
    from forcediff.analysis.records import episode_path

    return all(episode_path(folder, i).is_file() for i in scenes)


def _copy_if_changed(src: Path, dst: Path) -> bool:
    if dst.is_file() and filecmp.cmp(src, dst, shallow=False):
        return False
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)   # atomic: a killed copy never leaves half a file
    return True


def save(out: Path, results: Path, finished_runs: list[str]) -> int:
    """Mirror the finished files of ``out`` into ``results/archive``; returns how many changed."""
    out, dst = Path(out), archive_dir(results)
    return sum(_copy_if_changed(f, dst / f.relative_to(out)) for f in finished_files(out, finished_runs))


def restore(out: Path, results: Path) -> int:
    """Copy every archived file that ``out`` lacks back into it (files ``out`` has are never
    overwritten: they are this machine's newer state); returns how many were copied."""
    src_root, out = archive_dir(results), Path(out)
    if not src_root.is_dir():
        return 0
    n = 0
    for f in sorted(p for p in src_root.rglob("*") if p.is_file() and not p.name.endswith(".tmp")):
        dst = out / f.relative_to(src_root)
        if not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, dst)
            n += 1
    return n


def _flatten(d, prefix: str = "") -> dict:
    flat = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "."))
        else:
            flat[key] = v
    return flat


def settings_differences(archived: dict, current: dict) -> list[str]:
    """The config keys (dotted) whose values differ between two resolved training configs,
    apart from :data:`SETTINGS_IGNORED` and their sub-keys."""
    a, c = _flatten(archived), _flatten(current)

    def ignored(k: str) -> bool:
        return any(k == p or k.startswith(p + ".") for p in SETTINGS_IGNORED)

    missing = "<missing>"
    return sorted(k for k in set(a) | set(c) if not ignored(k) and a.get(k, missing) != c.get(k, missing))


def check_archived_config(run_dir: Path, current: dict, results: Path) -> None:
    """Refuse an archived run trained with other settings than ``current`` (the study's
    resolved training config), naming the keys and what to remove to retrain it."""
    from omegaconf import OmegaConf

    archived = OmegaConf.to_container(OmegaConf.load(Path(run_dir) / "config.yaml"), resolve=True)
    diff = settings_differences(archived, current)
    if diff:
        name = Path(run_dir).name
        raise StudyError(
            f"the archived run {name} ({archive_dir(results) / 'train' / name}) was trained with other "
            f"settings than this study's: {', '.join(diff)}. Its results cannot join this report; remove "
            f"{archive_dir(results) / 'train' / name}, {archive_dir(results) / 'eval' / name} and "
            f"{Path(run_dir)} to train it again")


# ----------------------------------------------------------------------------- the study's calls
def restore_archive(opts: dict) -> int:
    """Copy the archive of earlier sessions (``RESULTS/archive``) into ``OUT`` where it lacks it."""
    if Path(opts["results"]).resolve() == Path(opts["out"]).resolve():
        return 0
    return restore(opts["out"], opts["results"])


def save_archive(opts: dict, num_epochs: int, log) -> None:
    """Mirror what is final in ``OUT`` (records, finished runs' summaries, influence, the log)
    into ``RESULTS/archive``, so that another machine goes on from it."""
    if Path(opts["results"]).resolve() == Path(opts["out"]).resolve():
        return
    log.save()
    finished = [a for a in ABLATIONS if train_status(run_dir(opts, a), num_epochs).done]
    save(opts["out"], opts["results"], finished)
