"""``forcediff-study``: the paper's force ablation study in one resumable command, the same as
``python experiments/ablation_study.py`` in a source checkout (settings
``conf/study/ablation.yaml``, listed by ``forcediff-study --help``); :func:`run_beyond` is
``python experiments/beyond_study.py`` (``conf/study/beyond.yaml``).

Installed, the study's ``train.py`` and ``eval.py`` calls run in ``forcediff/study/run_root/``
(copies of the checkout's; links to them in a source tree), and the default results folder of
``scale=desk`` is ``results/desk`` below the current directory (in a checkout: below the
checkout).
"""

from __future__ import annotations

import sys

from forcediff.cli import exit_on_user_error
from forcediff.study.plan import PACKAGED_ROOT

INSTALLED = not (PACKAGED_ROOT / "train.py").is_symlink()
"""Whether this forcediff is an installed wheel (its run_root holds copies, not links)."""


def study_argv(argv: list[str], installed: bool) -> list[str]:
    """The study's arguments; installed, ``scale=desk`` without ``results=`` gets
    ``results=results/desk`` (the working directory's, not the package's)."""
    if not installed or any(a.startswith("results=") for a in argv):
        return list(argv)
    scale = [a.split("=", 1)[1] for a in argv if a.startswith("scale=")]
    return [*argv, "results=results/desk"] if scale and scale[-1] == "desk" else list(argv)


@exit_on_user_error
def run(argv: list[str], program: str = "forcediff-study") -> None:
    """Run the study (:func:`forcediff.study.ablation.main`) with ``argv``, its ``KEY=VALUE``
    arguments."""
    from forcediff.study.ablation import main as study_main

    study_main(study_argv(argv, installed=INSTALLED), program)


@exit_on_user_error
def run_beyond(argv: list[str], program: str) -> None:
    """Run the study beyond the paper (:func:`forcediff.study.beyond.main`) with ``argv``."""
    from forcediff.study.beyond import main as beyond_main

    beyond_main(list(argv), program)


def main() -> None:
    """Entry point of ``forcediff-study``."""
    run(sys.argv[1:], sys.argv[0] or "forcediff-study")
