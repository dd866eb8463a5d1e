"""What a study did, across sessions: stage timings and the exact commands, and its progress
lines."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, TypeVar

from forcediff.cli import DIE_WITH_PARENT_ENV

T = TypeVar("T")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
"""Signals that end a study (``kill``, a closed terminal, a session's end)."""


@contextmanager
def terminations_raise() -> Iterator[None]:
    """Within the block, :data:`STOP_SIGNALS` raise SystemExit(128 + signal) instead of ending
    the process on the spot, so that ``subprocess.run`` stops its child before the study ends:
    a killed study leaves no trainer running on, which its rerun would meet in the same run
    directory. Outside the main thread (where handlers cannot be set) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def say(msg: str, tag: str = "ablation") -> None:
    """Print one progress line of the study (``[ablation] ...``)."""
    print(f"[{tag}] {msg}", flush=True)


class Log:
    """Stage timings and the exact commands of every session, kept in ``OUT/timings.json`` and
    ``OUT/commands.txt`` (appended to, so the report shows all the study's work).

    ``cwd``: where the commands of :meth:`run` run (the folder holding ``train.py`` and
    ``eval.py``; :data:`forcediff.study.plan.ROOT` by default)."""

    def __init__(self, out: Path, cwd: Path | None = None):
        if cwd is None:
            from forcediff.study.plan import ROOT as cwd
        self.out, self.cwd = out, Path(cwd)
        t, c = out / "timings.json", out / "commands.txt"
        self.stages = json.loads(t.read_text()) if t.is_file() else []
        self.commands = c.read_text().splitlines() if c.is_file() else []

    def _stage(self, name: str, t0: float, rc: int) -> None:
        self.stages.append(
            {
                "stage": name,
                "wall_s": round(time.perf_counter() - t0, 1),
                "rc": rc,
                "when": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            }
        )
        self.save()

    def run(self, name: str, cmd: list[str]) -> None:
        """Run ``cmd`` (a train.py or eval.py call) as stage ``name``; SystemExit when it fails."""
        self.commands.append(shlex.join(cmd))
        print(f"\n[ablation] {name}: {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "disabled"))
        env[DIE_WITH_PARENT_ENV] = "1"      # the command ends with the study, even on SIGKILL
        with terminations_raise():
            r = subprocess.run(cmd, cwd=self.cwd, env=env)
        self._stage(name, t0, r.returncode)
        if r.returncode != 0:
            raise SystemExit(
                f"[ablation] stage '{name}' failed (exit {r.returncode}); see the output above. "
                "Run the same command again to continue."
            )

    def timed(self, name: str, description: str, fn: Callable[[], T]) -> T:
        """Run ``fn()`` in this process as stage ``name`` (``description`` goes to the commands)."""
        self.commands.append(f"# in-process: {description}")
        print(f"\n[ablation] {name}: {description}", flush=True)
        t0 = time.perf_counter()
        res = fn()
        self._stage(name, t0, 0)
        return res

    def save(self) -> None:
        """Write ``timings.json`` and ``commands.txt`` (the whole log, every session's)."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "commands.txt").write_text("\n".join(self.commands) + "\n")
        (self.out / "timings.json").write_text(json.dumps(self.stages, indent=2) + "\n")
