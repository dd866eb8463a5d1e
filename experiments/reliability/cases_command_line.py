"""Command lines Hydra itself refuses, before forcediff runs: type errors (``training.lr=abc``,
``seed=abc``), unknown keys (``training.lrr=1``), group options and settings that do not exist
(``scale=huge`` for train; for eval, which has no ``scale`` group, Hydra suggested
``+scale``), unparsable values, and an output folder that is a file (``run_dir=``, ``out=``:
a FileExistsError traceback). They used to print 6–8 lines with advice that does not apply.

*Refused cleanly*: the real command (``train.py`` / ``eval.py`` in a subprocess) exits with
status 2 and prints exactly one ``error: ...`` line naming the override (and the nearest known
key for a typo), no traceback, and creates nothing. *Data lost*: it exited 0 or started work.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

CLASS_NAME = "command line (Hydra)"
ROOT = Path(__file__).resolve().parents[2]


def _command(script: str, args: list[str], *needles: str, file_arg: str | None = None):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            extra = []
            if file_arg:
                f = Path(tmp) / "notes.txt"
                f.write_text("x")
                extra = [f"{file_arg}={f}"]
            env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled")
            env.pop("HYDRA_FULL_ERROR", None)
            r = subprocess.run([sys.executable, str(ROOT / script), *args, *extra], cwd=tmp, env=env,
                               capture_output=True, text=True, timeout=300)
            if r.returncode == 0:
                return "lost"
            lines = [s for s in r.stderr.splitlines() if s.strip()]
            if r.returncode != 2 or len(lines) != 1 or not lines[0].startswith("error: ") \
                    or any(n not in lines[0] for n in needles):
                raise AssertionError(f"exit {r.returncode}, stderr {r.stderr.strip()!r}")
            made = [p.name for p in Path(tmp).iterdir() if p.name != "notes.txt"]
            if made:
                raise AssertionError(f"created {made}")
        return "fine"
    return run


def cases():
    t = ["+ablation=wrench"]
    return [
        ("train training.lr=abc", _command("train.py", t + ["training.lr=abc"], "training.lr=abc",
                                           "Float")),
        ("train seed=abc", _command("train.py", t + ["seed=abc"], "seed=abc", "Integer")),
        ("train training.lrr=1", _command("train.py", t + ["training.lrr=1"], "'training.lrr'",
                                          "did you mean training.lr?")),
        ("train data.batchsize=8", _command("train.py", t + ["data.batchsize=8"],
                                            "did you mean data.batch_size?")),
        ("train scale=huge", _command("train.py", t + ["scale=huge"], "scale/huge",
                                      "desk, paper, smoke, test")),
        ("train training.lr=[1", _command("train.py", t + ["training.lr=[1"], "training.lr=[1")),
        ("train run_dir= a file", _command("train.py", t, "is a file", file_arg="run_dir")),
        ("eval scale=huge", _command("eval.py", ["scale=huge"], "no setting or config group 'scale'")),
        ("eval n_scene=3", _command("eval.py", ["n_scene=3"], "did you mean n_scenes?")),
        ("eval out= a file", _command("eval.py", ["checkpoint=x.pt"], "is a file", file_arg="out")),
    ]
