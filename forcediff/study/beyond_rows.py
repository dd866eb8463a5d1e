"""The rows of the study beyond the paper (:mod:`forcediff.study.beyond`): which trained policy
each row evaluates with which eval.py options, and which row of the ablation study it is
compared with."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION
from forcediff.study import log


@dataclass(frozen=True)
class Row:
    """One row of the results: which trained policy, evaluated with which eval.py overrides,
    compared with which row of the study."""

    policy: str  # "dropout" (trained here) or one of the study's four
    overrides: tuple[str, ...]
    reference: str  # the study's row it is compared with

    @property
    def trained_here(self) -> bool:
        """Whether the row's policy is trained by this study (the dropout policy)."""
        return self.policy == DROPOUT_ABLATION


ROWS: dict[str, Row] = {
    **{f"{DROPOUT_ABLATION}:{m}": Row(DROPOUT_ABLATION, (f"mask={m}",), m) for m in ABLATIONS},
    "baseline+guard": Row("baseline", ("guard=on",), "baseline"),
    "wrench_tactile+guard": Row("wrench_tactile", ("guard=on",), "wrench_tactile"),
    "wrench_tactile+ensemble": Row("wrench_tactile", ("execution.handoff=ensemble",), "wrench_tactile"),
    "wrench_tactile+blend": Row("wrench_tactile", ("execution.handoff=blend",), "wrench_tactile"),
}
"""The rows of ``summaries.json``, in the report's order."""
OUTCOMES_COMPARED = ("success", "excessive_force")
"""The outcomes each row is compared on with its study row (two-proportion z-tests)."""


def row_dir(name: str) -> str:
    """A row's folder name (``dropout:tactile`` -> ``dropout_tactile``)."""
    return name.replace(":", "_").replace("+", "_")


def scenes(opts: dict) -> range:
    """Scene indices of the rows (the study's): ``first_scene .. first_scene + n_scenes - 1``."""
    return range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"])


def default_study_folders(scale: str, study_out: Path | None = None) -> tuple[Path, Path]:
    """(STUDY_OUT, STUDY_RESULTS) when not given: the ablation study's working folder
    ``outputs/ablation_<scale>`` (or ``study_out``) and its results, ``results/desk`` at the desk
    scale, else STUDY_OUT itself."""
    from forcediff.study.plan import ROOT

    out = Path(study_out or f"outputs/ablation_{scale}").resolve()
    return out, (ROOT / "results" / "desk" if scale == "desk" else out)


def say(msg: str) -> None:
    """Print one progress line of the beyond study (``[beyond] ...``)."""
    log.say(msg, "beyond")
