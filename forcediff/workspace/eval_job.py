"""One policy to evaluate (:class:`PolicyJob`) and the evaluation's error."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping


class EvaluationError(RuntimeError):
    """Evaluation could not run (bad settings, unreadable checkpoint, failing worker)."""


@dataclass(frozen=True)
class PolicyJob:
    """One policy to evaluate: its name, output folder and how to build its agent.

    ``agent`` is a Hydra-style spec (``{"_target_": ..., ...}``, built with ``env=``) or a
    zero-argument-plus-``env`` callable; ``meta`` is stored in every record.
    """

    name: str
    out: Path
    agent: Any
    meta: Mapping[str, Any]
