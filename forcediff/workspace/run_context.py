"""Where a job runs: the directory it was started from, config paths resolved against it,
Hydra's run directory, and the job's log (rank 0)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

_LOG = logging.getLogger("forcediff.train")


def log(msg: str, rank: int = 0) -> None:
    """Log ``msg`` (INFO, logger ``forcediff.train``) from rank 0 only (every rank when ``rank``
    is None); under train.py Hydra sends it to the console and ``<run dir>/train.log``."""
    if rank == 0 or rank is None:
        _LOG.info(msg)


# ----------------------------------------------------------------------------- paths
def original_cwd() -> Path:
    """The directory train.py was started from (Hydra's original cwd when inside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            from hydra.utils import get_original_cwd

            return Path(get_original_cwd())
    except Exception:
        pass
    return Path.cwd()


def resolve_path(p: str | os.PathLike) -> Path:
    """Resolve a config path against the original working directory."""
    p = Path(os.path.expanduser(str(p)))
    return p if p.is_absolute() else (original_cwd() / p)


def hydra_run_dir() -> Path | None:
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            return Path(HydraConfig.get().runtime.output_dir)
    except Exception:
        pass
    return None
