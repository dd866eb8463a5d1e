"""``forcediff-train`` / ``python train.py``: train one policy (or a ``-m`` sweep of them).

After a single run it prints the command that evaluates the run's best policy and, when the
run directory is Hydra's dated default (no ``run_dir=`` given), points ``outputs/train/latest``
at it; a multirun prints its sweep folder instead.
"""

from __future__ import annotations

import atexit
import logging
import os
import shlex
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig

from forcediff.cli import CONF_DIR, exit_on_user_error

LATEST_LINK = Path("outputs") / "train" / "latest"
"""Link to the last single run's directory, relative to the directory train was started in."""

_LOG = logging.getLogger("forcediff.train")

try:
    from hydra.experimental.callback import Callback as _HydraCallback
except Exception:  # pragma: no cover
    _HydraCallback = object


def run_dir_overrides(argv: list[str]) -> list[str]:
    """Extra Hydra overrides for ``argv`` (the command line after the program name).

    Single runs: ``run_dir=PATH`` is also Hydra's run directory (logs and .hydra/ beside the
    checkpoints; with ``resume=true`` Hydra writes no .hydra/, so the first call's stays).
    Under torchrun only rank 0 owns a run directory: the other ranks get a
    throw-away one (the driver hands them rank 0's) and write no .hydra/ files."""
    if "-m" in argv or "--multirun" in argv or any(a.startswith("hydra.run.dir=") for a in argv):
        return []
    if int(os.environ.get("RANK", "0")) > 0:
        scratch = tempfile.mkdtemp(prefix=f"forcediff_rank{os.environ['RANK']}_")
        atexit.register(shutil.rmtree, scratch, ignore_errors=True)
        return [f"hydra.run.dir={scratch}", "hydra.output_subdir=null"]
    run_dir = [a.split("=", 1)[1] for a in argv if a.startswith("run_dir=")]
    if run_dir and run_dir[-1] not in ("null", "None", ""):
        # a resumed run keeps the first call's .hydra/ (a refused resume must not rewrite it)
        resuming = any(a.lower() in ("resume=true", "resume=1", "resume=yes") for a in argv)
        return [f"hydra.run.dir={run_dir[-1]}"] + (["hydra.output_subdir=null"] if resuming else [])
    return []


def program(name: str) -> str:
    """How the user calls the sibling command ``name`` (``"eval"``): ``python eval.py`` when
    this process was started as a ``*.py`` script of a checkout, else ``forcediff-eval``."""
    return f"python {name}.py" if sys.argv[0].endswith(".py") else f"forcediff-{name}"


def shown(path: Path, cwd: Path) -> str:
    """``path`` relative to ``cwd`` when below it (shorter to read and to copy), else absolute."""
    path, cwd = Path(os.path.abspath(path)), Path(os.path.abspath(cwd))   # links stay links
    try:
        return str(path.relative_to(cwd))
    except ValueError:
        return str(path)


def update_latest(run_dir: Path, cwd: Path) -> Path | None:
    """Point ``cwd/outputs/train/latest`` at ``run_dir`` (replaced atomically); returns the
    link, or None where the file system has no symbolic links."""
    link = cwd / LATEST_LINK
    link.parent.mkdir(parents=True, exist_ok=True)
    try:
        target = os.path.relpath(run_dir.resolve(), link.parent.resolve())
        tmp = link.with_name(f".latest.{os.getpid()}")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(target, target_is_directory=True)
        os.replace(tmp, link)
    except OSError:
        return None
    return link


def evaluation_command(run_dir: Path, cwd: Path) -> str:
    """The command that evaluates the run's lowest-validation-loss policy (its pickle-free
    ``checkpoints/best/``, else ``checkpoints/latest.pt``) into ``run_dir/eval``."""
    from forcediff.workspace.training_run import BEST_EXPORT, CHECKPOINT_DIR, LATEST

    ck = run_dir / CHECKPOINT_DIR / BEST_EXPORT
    if not ck.is_dir():
        ck = run_dir / CHECKPOINT_DIR / LATEST
    return (f"{program('eval')} checkpoint={shlex.quote(shown(ck, cwd))} "
            f"out={shlex.quote(shown(run_dir / 'eval', cwd))}")


def announce_run(cfg: DictConfig) -> None:
    """After a single run on rank 0: print how to evaluate it and, for a run in Hydra's dated
    default folder, update ``outputs/train/latest``."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from forcediff.workspace.run_context import hydra_run_dir, original_cwd, resolve_path

    if int(os.environ.get("RANK", "0")) > 0 or HydraConfig.get().mode != RunMode.RUN:
        return
    run_dir = resolve_path(cfg.run_dir) if cfg.run_dir else hydra_run_dir()
    if run_dir is None or not run_dir.is_dir():
        return
    cwd = original_cwd()
    link = None if cfg.run_dir else update_latest(run_dir, cwd)
    if link is not None:
        _LOG.info(f"{shown(link, cwd)} -> {shown(run_dir, cwd)}")
    _LOG.info(f"evaluate it with:\n  {evaluation_command(run_dir, cwd)}")


class SweepSummaryCallback(_HydraCallback):
    """Hydra callback: at the end of a multirun print the sweep folder (one run dir per job)
    and how to evaluate all of its policies together."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from forcediff.workspace.run_context import original_cwd

        sweep = Path(config.hydra.sweep.dir)
        sweep = sweep if sweep.is_absolute() else original_cwd() / sweep
        _LOG.info(f"sweep folder: {shown(sweep, original_cwd())} (one run directory per job); evaluate "
                  f"them together with {program('eval')} 'checkpoints=[A,B,...]' with A, B the jobs' "
                  "checkpoints/best")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
@exit_on_user_error
def _main(cfg: DictConfig) -> float:
    from forcediff.workspace.train import train

    result = train(cfg)
    announce_run(cfg)
    return result


def main() -> None:
    """Entry point of ``forcediff-train`` and ``python train.py``."""
    import forcediff.workspace.config  # noqa: F401  (registers the schema `train_schema` and the ablation group)
    from forcediff.cli.hydra_errors import run_hydra_main

    sys.argv += run_dir_overrides(sys.argv[1:])
    run_hydra_main(_main, "config", program("train"), output_keys=("run_dir", "hydra.run.dir"))
