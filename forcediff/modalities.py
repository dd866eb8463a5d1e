"""Modality masks: which force modalities a policy sees. The one definition of the paper's
ablations, used by the ``+ablation=NAME`` config group (registered from :data:`ABLATIONS` in
:mod:`forcediff.workspace.config`), the policy and its encoder, checkpoint rebuilding and the
evaluation's policy names.

A mask is a plain ``{"wrench": bool, "tactile": bool}``, true = visible. A hidden modality's
normalised input is replaced by zeros before its encoder (``ObsEncoder.apply_masks``), in
training and inference alike, so the four ablations share one architecture and differ only in
what they see. At evaluation time a further mask can hide more (:func:`combine`), e.g. to ask
a policy trained with modality dropout how it does without its tactile input.

Modality dropout (``+ablation=dropout``, :data:`DROPOUT_ABLATION`): one policy that sees both
modalities and is trained with each hidden at random (``training.modality_dropout``,
:func:`check_dropout`), with the applied mask as a network input, so that it can be evaluated
under any of the four masks (:func:`policy_name`).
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

DROPOUT_ABLATION = "dropout"
"""The ``+ablation=`` name of the modality-dropout policy, and the prefix of its evaluation
names (``dropout:<mask>``)."""
DROPOUT_MODALITIES: dict[str, bool] = ABLATIONS["wrench_tactile"]
"""The dropout policy's trained mask: both modalities visible (dropout hides them at random)."""
DROPOUT_P: dict[str, float] = {"wrench": 0.5, "tactile": 0.5}
"""The dropout ablation's default probabilities of hiding each modality, independently per
training sample: at 0.5 each of the four masks is seen by a quarter of the samples, so no
evaluation mask is favoured over another."""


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


def check_dropout(p) -> dict[str, float] | None:
    """Validate modality-dropout probabilities ``{"wrench": p, "tactile": p}`` (a missing key =
    0) and return them as a plain dict with every :data:`MASKABLE` key, or ``None`` when dropout
    is off (``p`` is None or every probability is 0).

    Raises:
        ValueError: an unknown key, or a value that is not a number in [0, 1], naming it.
    """
    if p is None:
        return None
    p = dict(p)
    extra = sorted(set(p) - set(MASKABLE))
    if extra:
        raise ValueError(f"modality_dropout: unknown modality {extra[0]!r} (known: {list(MASKABLE)})")
    out = {}
    for k in MASKABLE:
        v = p.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"modality_dropout.{k} must be a probability in [0, 1], got {v!r}")
        out[k] = float(v)
    return out if any(out.values()) else None


def policy_name(trained: Mapping[str, bool], at_eval: Mapping[str, bool] | None = None,
                mask_input: bool = False) -> str:
    """A policy's name in evaluation summaries. A dedicated policy keeps the name of its trained
    mask whatever ``at_eval`` hides; a policy with a mask input (the modality-dropout policy) is
    named ``dropout:`` + the ablation of the mask it applies (:func:`combine` of ``trained`` and
    ``at_eval``), e.g. ``dropout:tactile``."""
    if not mask_input:
        return ablation_name(trained)
    return f"{DROPOUT_ABLATION}:{ablation_name(combine(trained, at_eval))}"
