"""Whether a row of the study beyond the paper may be compared with its study row: a row that
evaluates one of the study's policies must have evaluated the same weights as the study's row
(a row kept from a call before the study was retrained did not), and the dropout policy must
have been trained on the study's demonstrations."""

from __future__ import annotations

from pathlib import Path

from forcediff.modalities import DROPOUT_ABLATION
from forcediff.study.beyond_rows import ROWS
from forcediff.study.resume import TRAIN_DIR, run_config_section


def _short_id(content_id: str) -> str:
    """``sha256:92da7588…`` -> ``92da7588``: enough of a content id to tell two apart."""
    return str(content_id).split(":")[-1][:8]


def weights_mismatch(row: dict, study_row: dict) -> str | None:
    """Why the two summaries (``summaries.json`` entries) evaluated different weights, or None.

    By their ``checkpoint_id`` (content ids) where both have one; otherwise, for summaries of
    records without a content id, by the epoch the weights were saved after. None when neither
    says (nothing to tell them apart by)."""
    a, b = row.get("checkpoint_id"), study_row.get("checkpoint_id")
    if a and b:
        return None if a == b else f"weights {_short_id(a)}, the study's row {_short_id(b)}"
    ea, eb = row.get("epoch"), study_row.get("epoch")
    if ea is not None and eb is not None and int(ea) != int(eb):
        return f"a policy saved after epoch {int(ea)}, the study's row after epoch {int(eb)}"
    return None


def _dataset(run_dir: Path) -> str | None:
    """``task.dataset_path`` of a run's ``config.yaml`` (None without it)."""
    return (run_config_section(run_dir, "task") or {}).get("dataset_path")


def dataset_mismatch(opts: dict, study_policy: str) -> str | None:
    """Why the dropout policy (``OUT/train/dropout``) and the study's ``study_policy``
    (``STUDY_OUT/train/<policy>``) were trained on different demonstrations, or None (the same
    buffer, or a run's config is not on this machine)."""
    mine = _dataset(opts["out"] / TRAIN_DIR / DROPOUT_ABLATION)
    theirs = _dataset(opts["study_out"] / TRAIN_DIR / study_policy)
    if mine is None or theirs is None or Path(mine) == Path(theirs):
        return None
    return f"trained on {Path(mine).parent.name}, the study's `{study_policy}` on {Path(theirs).parent.name}"


def policy_mismatches(opts: dict, summaries: dict[str, dict], reference: dict[str, dict]) -> dict[str, str]:
    """{row: why it is not compared with its study row} for the rows of ``summaries`` whose
    study row in ``reference`` evaluated another policy (:func:`weights_mismatch`) or, for the
    dropout rows, a policy trained on other demonstrations (:func:`dataset_mismatch`)."""
    out = {}
    for name, sm in summaries.items():
        row = ROWS[name]
        ref = reference.get(row.reference)
        if ref is None:
            continue
        why = dataset_mismatch(opts, row.reference) if row.trained_here else weights_mismatch(sm, ref)
        if why:
            out[name] = why
    return out
