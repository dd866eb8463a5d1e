"""Which stages of a study run in one call (``only=``, ``stop_after=``), and the study's error."""

from __future__ import annotations

from dataclasses import dataclass

from forcediff.workspace.config import ConfigError

STAGES: tuple[str, ...] = ("pretrain", "collect", "train", "evaluate", "influence", "report")
"""The study's stages in order; ``train`` includes the learning curve's evaluations."""


class StudyError(ConfigError):
    """The study cannot go on (bad option, stale or inconsistent working folder); a user
    error, so a command ends with its message on one line."""


@dataclass(frozen=True)
class Selection:
    """Which stages (and which policies within a stage) this call runs.

    ``only``: {stage: None (every policy) or a set of names}; empty = every stage.
    ``stop_after``: the last stage to run (None = through ``report``).
    ``names``: the only policies and rows any stage runs for (None = all; a data-scaling
    point's two policies).
    """

    only: dict
    stop_after: str | None = None
    names: frozenset | None = None

    @classmethod
    def parse(cls, only: str | None, stop_after: str | None) -> "Selection":
        """``only="train:wrench_tactile,evaluate"`` -> train of that policy, then every evaluation."""
        sel: dict = {}
        for part in [p.strip() for p in (only or "").split(",") if p.strip()]:
            stage, _, name = part.partition(":")
            if stage not in STAGES:
                raise StudyError(f"only={only!r}: unknown stage {stage!r}; stages: {list(STAGES)}")
            if name:
                if sel.get(stage, set()) is not None:
                    sel.setdefault(stage, set()).add(name)
            else:
                sel[stage] = None
        if stop_after is not None and stop_after not in STAGES:
            raise StudyError(f"stop_after={stop_after!r}: choose one of {list(STAGES)}")
        return cls(sel, stop_after)

    def stage(self, stage: str) -> bool:
        """Whether ``stage`` runs in this call."""
        if self.stop_after is not None and STAGES.index(stage) > STAGES.index(self.stop_after):
            return False
        return not self.only or stage in self.only

    def wants(self, stage: str, name: str) -> bool:
        """Whether ``stage`` runs for policy (or ``expert``) ``name``."""
        if not self.stage(stage) or (self.names is not None and name not in self.names):
            return False
        names = self.only.get(stage) if self.only else None
        return names is None or name in names


