"""``forcediff-study``: the paper's force ablation study in one resumable command, the same
as ``python experiments/ablation_study.py`` in a source checkout (arguments ``key=value``,
listed by ``forcediff-study --help``).

``study_root/`` holds what the study script needs beside it, ``conf/``, ``train.py`` and
``experiments/ablation_study.py``: links to the checkout's files in a source tree, copies of
them in an installed wheel. Installed, the default results folder of ``scale=desk`` is
``results/desk`` below the current directory (in a checkout: below the checkout).
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

from forcediff.cli import exit_on_user_error

STUDY_ROOT = Path(__file__).resolve().parent / "study_root"
SCRIPT = STUDY_ROOT / "experiments" / "ablation_study.py"


def study_argv(argv: list[str], installed: bool) -> list[str]:
    """The study's arguments; installed, ``scale=desk`` without ``results=`` gets
    ``results=results/desk`` (the working directory's, not the package's)."""
    if not installed or any(a.startswith("results=") for a in argv):
        return list(argv)
    scale = [a.split("=", 1)[1] for a in argv if a.startswith("scale=")]
    return [*argv, "results=results/desk"] if scale and scale[-1] == "desk" else list(argv)


@exit_on_user_error
def run(argv: list[str]) -> None:
    """Run the study script with ``argv`` (its ``key=value`` arguments)."""
    if any(a in ("-h", "--help") for a in argv):
        doc = runpy.run_path(str(SCRIPT), run_name="forcediff_study")["__doc__"]
        print(doc.replace("python experiments/ablation_study.py", "forcediff-study"))
        return
    module = runpy.run_path(str(SCRIPT), run_name="forcediff_study")
    module["main"](study_argv(argv, installed=not SCRIPT.is_symlink()))


def main() -> None:
    """Entry point of ``forcediff-study``."""
    run(sys.argv[1:])
