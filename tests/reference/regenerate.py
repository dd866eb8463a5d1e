"""Regenerate the frozen reference outputs when a change of behaviour is intended.

Run from the repository root::

    python -m tests.reference.regenerate                    # every output file and the manifest
    python -m tests.reference.regenerate --only tactile     # some of: policy, tactile, schedulers, normalizer
    python -m tests.reference.regenerate --new-inputs       # draw the fixed inputs anew (cases.make_inputs)

It recomputes the outputs from the committed inputs (``inputs.safetensors``) with one thread,
writes them as safetensors beside this file (or into ``--out DIR``), records in
``manifest.json`` the platform that made each file and the policies' configs and weights' sums,
and prints which outputs moved against the files it replaces. It refuses references whose
thresholded values sit too close to their threshold (a gripper value within 1e-3 of 0.5, a
quaternion within 1e-3 of the hemisphere boundary), where a float32 rounding difference could
flip them. Commit the files it writes
together with the change that moved them, and say in the commit message what moved and why.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from . import cases
from .tolerances import bitwise_mismatch

THRESHOLD_MARGIN = 1e-3
"""Least distance of a reference's gripper value from 0.5 and of its quaternion's w from 0."""


def load_reference(folder: Path, name: str) -> dict[str, torch.Tensor]:
    """A reference file: ``folder``'s copy when it has one, else the committed one."""
    path = folder / name
    return load_file(path if path.exists() else cases.REFERENCE_DIR / name)


def threshold_margins(policy, obs: dict[str, torch.Tensor], mask,
                      actions: torch.Tensor) -> tuple[float, float]:
    """(least |g - 0.5| of the un-thresholded gripper values, least |w| of the quaternions) of
    one frozen ``predict_action`` call; the gripper values are read where the policy
    un-normalises its sample."""
    seen = []
    unnormalize = policy.normalizer.unnormalize

    def spy(key, y):
        out = unnormalize(key, y)
        if key == cases.ACTION_KEY:
            seen.append(out)
        return out

    policy.normalizer.unnormalize = spy
    try:
        again = cases.policy_actions(policy, obs, mask)
    finally:
        del policy.normalizer.unnormalize
    if not torch.equal(again, actions):
        raise RuntimeError("predict_action is not deterministic for a fixed generator")
    start = policy.n_obs_steps - 1
    grip = seen[-1][:, start:start + policy.n_action_steps, -1]
    return float((grip - 0.5).abs().min()), float(actions[..., 6].abs().min())


def policy_outputs(inputs, normalizer_state) -> tuple[dict[str, torch.Tensor], dict]:
    """``predict_action`` of every case, the first sampling noise, and the manifest's part
    (configs, weight sums per architecture)."""
    obs = cases.observations(inputs)
    tensors = {"noise": cases.initial_noise()}
    manifest = {"cases": {}, "weight_sums": {}}
    for case in cases.POLICY_CASES:
        policy, actions = cases.run_policy_case(case, obs, normalizer_state)
        for (name, mask) in cases.policy_output_names(case):
            grip, quat = threshold_margins(policy, obs, mask, actions[name])
            if min(grip, quat) < THRESHOLD_MARGIN:
                raise SystemExit(f"{name}: a thresholded value is within {min(grip, quat):.2g} of its "
                                 f"threshold (need {THRESHOLD_MARGIN}); change cases.NOISE_SEED or the "
                                 "inputs")
        tensors |= actions
        manifest["cases"][case] = {"config": cases.policy_config(policy)}
        sums = cases.weight_sums(policy)
        arch = manifest["weight_sums"].setdefault(cases.weight_architecture(case), sums)
        if arch != sums:
            raise SystemExit(f"policy {case}: seeded weights differ from the other cases of its architecture")
    return tensors, manifest


def compute(only: list[str], inputs, folder: Path) -> tuple[dict[str, dict[str, torch.Tensor]], dict]:
    """The selected output files' tensors, and the manifest's policy part (empty without policy)."""
    out: dict[str, dict[str, torch.Tensor]] = {}
    if "normalizer" in only:
        with tempfile.TemporaryDirectory() as tmp:
            out["normalizer"] = cases.normalizer_outputs(inputs, Path(tmp) / "buffer.zarr")
    if "tactile" in only:
        out["tactile"] = cases.tactile_outputs(inputs)
    if "schedulers" in only:
        out["schedulers"] = cases.scheduler_outputs(inputs)
    manifest = {}
    if "policy" in only:
        norm = out.get("normalizer") or load_reference(folder, cases.OUTPUT_FILES["normalizer"])
        out["policy"], manifest = policy_outputs(inputs, norm)
    return out, manifest


def describe_changes(file: str, new: dict[str, torch.Tensor], path: Path) -> list[str]:
    """Lines naming every output of ``file`` that differs from the file at ``path`` (if any)."""
    if not path.exists():
        return [f"{file}: new file"]
    old = load_file(path)
    lines = [f"{file}/{k}: removed" for k in sorted(set(old) - set(new))]
    lines += [f"{file}/{k}: new" for k in sorted(set(new) - set(old))]
    for k in sorted(set(new) & set(old)):
        if m := bitwise_mismatch(f"{file}/{k}", new[k], old[k]):
            lines.append(m)
    return lines or [f"{file}: unchanged"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reference.regenerate",
                                description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=cases.REFERENCE_DIR,
                   help="folder to write (default: tests/reference)")
    p.add_argument("--only", default=",".join(cases.OUTPUT_FILES),
                   help=f"comma-separated output files to regenerate, of {list(cases.OUTPUT_FILES)}")
    p.add_argument("--new-inputs", action="store_true", help="draw the fixed inputs anew (cases.make_inputs)")
    args = p.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(only) - set(cases.OUTPUT_FILES))
    if unknown:
        p.error(f"--only: unknown output file(s) {unknown}; known: {list(cases.OUTPUT_FILES)}")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.new_inputs:
        drawn = {k: torch.from_numpy(v) for k, v in cases.make_inputs().items()}
        save_file(drawn, args.out / cases.INPUTS_FILE)
    inputs = load_reference(args.out, cases.INPUTS_FILE)
    with cases.one_thread():
        outputs, policy_manifest = compute(only, inputs, args.out)
    for file, tensors in outputs.items():
        path = args.out / cases.OUTPUT_FILES[file]
        print("\n".join(describe_changes(file, tensors, path)))
        save_file({k: v.contiguous() for k, v in tensors.items()}, path,
                  metadata={"regenerate": "python -m tests.reference.regenerate"})
    manifest_path = args.out / cases.MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.update(policy_manifest)
    manifest.setdefault("platforms", {}).update({file: cases.platform() for file in outputs})
    manifest["threads"] = 1
    manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    written = ", ".join(cases.OUTPUT_FILES[f] for f in outputs)
    print(f"wrote {written} and {cases.MANIFEST_FILE} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
