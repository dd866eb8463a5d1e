"""Modality masks: which force modalities a policy sees. The one definition of the paper's
ablations, used by the ``+ablation=NAME`` config group (registered from :data:`ABLATIONS` in
:mod:`forcediff.workspace.config`), the policy and its encoder, checkpoint rebuilding and the
evaluation's policy names.

A mask is a plain ``{"wrench": bool, "tactile": bool}``, true = visible. A hidden modality's
normalised input is replaced by zeros before its encoder (``ObsEncoder.apply_masks``), in
training and inference alike, so the four ablations share one architecture and differ only in
what they see. At evaluation time a further mask can hide more (:func:`combine`), e.g. to ask
a policy trained with modality dropout how it does without its tactile input.
"""

from __future__ import annotations

from typing import Mapping

MASKABLE: tuple[str, ...] = ("wrench", "tactile")
"""Observation keys a mask can hide; the keys of every mask."""

ABLATIONS: dict[str, dict[str, bool]] = {
    "baseline": {"wrench": False, "tactile": False},
    "wrench": {"wrench": True, "tactile": False},
    "tactile": {"wrench": False, "tactile": True},
    "wrench_tactile": {"wrench": True, "tactile": True},
}
"""The paper's four policies by name: which force modalities each sees (true = visible)."""


def check_modalities(modalities) -> dict[str, bool]:
    """Validate a mask ``{"wrench": bool, "tactile": bool}`` and return it as a plain dict.

    Raises:
        ValueError: missing or extra keys, or a value that is not a bool, naming it.
    """
    if modalities is None or set(dict(modalities)) != set(MASKABLE):
        raise ValueError(f"modalities must have exactly the keys {list(MASKABLE)} (true = visible), "
                         f"got {None if modalities is None else dict(modalities)}")
    out = {}
    for k in MASKABLE:
        v = dict(modalities)[k]
        if not isinstance(v, bool):
            raise ValueError(f"modalities.{k} must be a bool, got {v!r}")
        out[k] = v
    return out


def ablation_name(modalities: Mapping[str, bool]) -> str:
    """The ablation whose mask equals ``modalities`` (a missing key counts as hidden):
    ``baseline``, ``wrench``, ``tactile`` or ``wrench_tactile``."""
    want = {k: bool(modalities.get(k, False)) for k in MASKABLE}
    return next(name for name, mask in ABLATIONS.items() if mask == want)


def combine(trained: Mapping[str, bool], at_eval: Mapping[str, bool] | None) -> dict[str, bool]:
    """The mask a policy applies when ``at_eval`` is chosen at evaluation time on top of the
    mask it was ``trained`` with: visible only where both say visible (an evaluation mask can
    hide a modality, never show one the policy was trained without). ``None`` = as trained."""
    trained = check_modalities(trained)
    if at_eval is None:
        return trained
    at_eval = check_modalities(at_eval)
    return {k: trained[k] and at_eval[k] for k in MASKABLE}
