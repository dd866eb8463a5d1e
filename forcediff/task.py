"""Task definition shared by the simulator and the real robot: scene seed ranges, home pose,
goal region and the success test live here (DESIGN.md §2 "Home and goal").

Training scenes and evaluation scenes come from disjoint seed ranges, defined only here.
"""

from __future__ import annotations

TRAIN_SEED_START: int = 0
"""Demonstration scenes use seeds TRAIN_SEED_START, TRAIN_SEED_START + 1, ..."""
EVAL_SEED_START: int = 1_000_000
"""Evaluation scenes use seeds EVAL_SEED_START, EVAL_SEED_START + 1, ... (never trained on)."""
SEED_RANGE_SIZE: int = 1_000_000


def train_seed(i: int) -> int:
    """The i-th training scene seed."""
    if not 0 <= i < SEED_RANGE_SIZE:
        raise ValueError(f"training scene index {i} out of range [0, {SEED_RANGE_SIZE})")
    return TRAIN_SEED_START + i


def eval_seed(i: int) -> int:
    """The i-th evaluation scene seed (disjoint from every training seed)."""
    if not 0 <= i < SEED_RANGE_SIZE:
        raise ValueError(f"evaluation scene index {i} out of range [0, {SEED_RANGE_SIZE})")
    return EVAL_SEED_START + i


def is_eval_seed(seed: int) -> bool:
    return EVAL_SEED_START <= seed < EVAL_SEED_START + SEED_RANGE_SIZE
