"""Scratch, pre-trained + fine-tuned and pre-trained + frozen encoders at the same wall-clock
budget: ``wrench_tactile`` at desk scale, the same demonstrations and seed, each trained by the
ablation study's own stages and measured closed loop on ``eval_seed`` 40-49 (success, excessive
force, modality influence, report).

    python experiments/benchmarks/bench_train_step.py --config desk --compare-frozen --json step.json
    python experiments/encoder_comparison.py --bench step.json --budget-s 1800 --workers 2
    python experiments/encoder_comparison.py --bench step.json --variants frozen --dry-run

The budget becomes a step count per variant: ``budget_s`` over the step time that
``bench_train_step.py --compare-frozen`` measured (``end_to_end_step_s`` for scratch and
fine-tuning, ``frozen_step_s`` for frozen encoders), in ``EPOCHS`` equal epochs. The frozen
variant's one-off feature cache is not in its step time; its cost is in its training log.
Each variant works in ``outputs/encoder_comparison/<variant>/`` and resumes there
(the study keeps finished stages). The encoders are ``forcediff-pretrain``'s files
(``data/encoders/``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = Path("outputs/encoder_comparison")
BUFFER = Path("data/sim_cabinet_desk_operator/demos.zarr")
EPOCHS = 8
"""Epochs of each variant's budget (checkpoints and validation fall at its eighths, as at desk
scale)."""

RANDOM = ["train.policy.camera_pretrained=false", "train.policy.tactile_pretrained=false"]
PRETRAINED = ["train.policy.camera_pretrained=sim", "train.policy.tactile_pretrained=sim"]
TRAINED = ["train.policy.freeze_camera=false", "train.policy.freeze_tactile=false"]
FROZEN = ["train.policy.freeze_camera=true", "train.policy.freeze_tactile=true"]
VARIANTS = {
    "scratch": (RANDOM + TRAINED, "end_to_end_step_s"),
    "finetune": (PRETRAINED + TRAINED, "end_to_end_step_s"),
    "frozen": (PRETRAINED + FROZEN, "frozen_step_s"),
}
"""variant -> (train.py overrides, the bench key of its step time): every encoder setting
explicit, whatever the desk scale's defaults are."""


def steps_per_epoch(budget_s: float, step_s: float) -> int:
    """Optimiser steps per epoch so that ``EPOCHS`` epochs of ``step_s`` seconds fill
    ``budget_s`` seconds (at least one step)."""
    if budget_s <= 0 or step_s <= 0:
        raise SystemExit(f"budget and step time must be positive, got {budget_s} s and {step_s} s")
    return max(1, int(budget_s / step_s / EPOCHS))


def variant_command(name: str, bench: dict, budget_s: float, dataset: Path, workers: int) -> list[str]:
    """The ablation study's command that trains and measures ``wrench_tactile`` as ``name``."""
    overrides, key = VARIANTS[name]
    if key not in bench:
        raise SystemExit(f"the bench JSON has no {key!r}: run bench_train_step.py --compare-frozen --json")
    out = OUT / name
    per_epoch = steps_per_epoch(budget_s, float(bench[key]))
    return [sys.executable, str(ROOT / "experiments/ablation_study.py"), "scale=desk",
            f"dataset={dataset}", f"out={out}", f"results={out / 'results'}",
            "only=train:wrench_tactile,evaluate:wrench_tactile,influence:wrench_tactile,report",
            "first_scene=40", "n_scenes=10", "curve=false", "expert=false", "ship=false",
            f"workers={workers}", f"train.training.num_epochs={EPOCHS}",
            f"train.training.max_steps_per_epoch={per_epoch}", *overrides]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", required=True, help="bench_train_step.py --compare-frozen --json output")
    ap.add_argument("--budget-s", type=float, default=1800.0, help="training wall budget per variant (s)")
    ap.add_argument("--variants", nargs="+", choices=sorted(VARIANTS),
                    default=["frozen", "finetune", "scratch"])
    ap.add_argument("--dataset", default=str(BUFFER))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dry-run", action="store_true", help="print the commands")
    a = ap.parse_args()
    bench = json.loads(Path(a.bench).read_text())
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bench.json").write_text(json.dumps(bench, indent=1))
    for name in a.variants:
        cmd = variant_command(name, bench, a.budget_s, Path(a.dataset), a.workers)
        print(f"{name}: {' '.join(cmd)}", flush=True)
        if not a.dry_run:
            subprocess.run(cmd, check=True, cwd=ROOT)


if __name__ == "__main__":
    main()
