"""Command-line entry points: ``forcediff-train``, ``forcediff-eval``, ``forcediff-collect``,
``forcediff-study`` and ``forcediff-convert`` (``train.py``, ``eval.py`` and the experiment
scripts of a source checkout are thin wrappers around the same functions).

The Hydra configs are read from :data:`CONF_DIR`, ``forcediff/conf``: in a source checkout a
symbolic link to the top-level ``conf/`` (the one place configs are edited), in an installed
wheel a copy of it.

User errors (a wrong key or value, an unreadable checkpoint or dataset, a path that does not
exist) end the command with one ``error: ...`` line on stderr and exit status
:data:`USER_ERROR_EXIT`; anything else is a bug and keeps its traceback. Hydra's own errors
(a mistyped override, an unknown key or group option, an output folder that is a file) are
turned into the same one line by :func:`forcediff.cli.hydra_errors.run_hydra_main`.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
"""The Hydra config directory (``config.yaml`` for training, ``eval.yaml``, ``collect.yaml``)."""
USER_ERROR_EXIT = 2
"""Exit status of a command stopped by a user error (argparse's status for bad arguments)."""
DIE_WITH_PARENT_ENV = "FORCEDIFF_DIE_WITH_PARENT"
"""Set to ``1`` by a study for the ``train.py`` / ``eval.py`` it runs: the command then ends
(SIGTERM) when the study's process dies, even by SIGKILL (:func:`forcediff.workers.die_with_parent`)."""


class _CommandState:
    """Whether the command function itself has started (:func:`exit_on_user_error` sets it):
    an error after that is the command's own, not Hydra's composing of its config
    (:func:`forcediff.cli.hydra_errors.run_hydra_main` reads it)."""

    started: bool = False


command_state = _CommandState()


def user_error_types() -> tuple[type[BaseException], ...]:
    """The exception classes that report a user's mistake rather than a bug in forcediff."""
    from forcediff.collect import CollectionError
    from forcediff.data.replay_buffer import ReplayBufferError
    from forcediff.schema import SchemaError
    from forcediff.stored.targets import TargetError
    from forcediff.workspace.checkpoint import CheckpointError
    from forcediff.workspace.config import ConfigError, MissingPathError
    from forcediff.workspace.evaluate import EvaluationError
    from forcediff.workspace.run_lock import RunDirBusy

    return (ConfigError, MissingPathError, CheckpointError, EvaluationError, SchemaError,
            ReplayBufferError, CollectionError, TargetError, RunDirBusy)


def one_line(err: BaseException) -> str:
    """``err``'s message on one line (its lines joined by ``"; "``)."""
    lines = [s.strip() for s in str(err).splitlines() if s.strip()]
    return "; ".join(lines) or type(err).__name__


def exit_on_user_error(fn):
    """Decorator for a command's main function: a user error (:func:`user_error_types`)
    prints ``error: <message>`` to stderr and exits with :data:`USER_ERROR_EXIT`, without a
    traceback; every other exception propagates unchanged. With :data:`DIE_WITH_PARENT_ENV`
    set (a study's command) the command first asks to end with its parent process."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        command_state.started = True
        if os.environ.pop(DIE_WITH_PARENT_ENV, "") == "1":
            from forcediff.workers import die_with_parent

            die_with_parent(os.getppid())
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            if isinstance(e, user_error_types()):
                print(f"error: {one_line(e)}", file=sys.stderr, flush=True)
                raise SystemExit(USER_ERROR_EXIT) from None
            raise

    return wrapper


def existing_path(path, what: str) -> Path:
    """``path`` as a :class:`~pathlib.Path` when it exists; else a ``MissingPathError`` saying
    which argument (``what``, e.g. ``"checkpoint"``) named it."""
    from forcediff.workspace.config import MissingPathError

    p = Path(str(path)).expanduser()
    if not p.exists():
        raise MissingPathError(f"{what}={path}: no such file or folder")
    return p
