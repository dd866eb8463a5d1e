"""Frozen reference outputs (tests/reference/README.md): ``predict_action`` of the four
ablations and of the dropout policy on seeded weights, noise and fixed inputs, the tactile image
of fixed taxel forces, DDIM and DDPM trajectories, and the normaliser of a fixed small buffer,
recomputed and compared with the committed files, within the portable tolerances of
``tests/reference/tolerances.py`` everywhere and bitwise on the platform that made them.

A change that moves any of them on purpose regenerates them:
``python -m tests.reference.regenerate``."""

from __future__ import annotations

import json

import pytest
import torch
from reference import cases, regenerate
from reference.tolerances import (
    ACTION_ATOL,
    bitwise_mismatch,
    mismatch,
    weight_sums_mismatch,
)
from safetensors.torch import load_file

from forcediff.modalities import ABLATIONS
from forcediff.tactile import tactile_image_torch

REFERENCE_BYTES_LIMIT = 1_000_000
"""The committed reference files together stay within 1 MB."""


@pytest.fixture(scope="module")
def frozen() -> dict[str, dict[str, torch.Tensor]]:
    """The committed output files, file key -> name -> tensor."""
    return {file: load_file(cases.REFERENCE_DIR / name) for file, name in cases.OUTPUT_FILES.items()}


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((cases.REFERENCE_DIR / cases.MANIFEST_FILE).read_text())


@pytest.fixture(scope="module")
def inputs() -> dict[str, torch.Tensor]:
    return load_file(cases.REFERENCE_DIR / cases.INPUTS_FILE)


@pytest.fixture(scope="module")
def policy_runs(inputs, frozen):
    """case -> (policy, output name -> actions, weight sums), built on the frozen normaliser,
    one thread."""
    obs = cases.observations(inputs)
    runs = {}
    with cases.one_thread():
        for case in cases.POLICY_CASES:
            policy, actions = cases.run_policy_case(case, obs, frozen["normalizer"])
            runs[case] = (policy, actions, cases.weight_sums(policy))
    return runs


def _problems(file: str, got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> list[str]:
    problems = [f"{file}/{k}: no longer computed" for k in sorted(set(want) - set(got))]
    problems += [f"{file}/{k}: not in the reference (regenerate)" for k in sorted(set(got) - set(want))]
    for k in sorted(set(got) & set(want)):
        if m := mismatch(file, k, got[k], want[k], want):
            problems.append(m)
    return problems


def test_reference_files_are_small_and_pickle_free():
    files = sorted(p for p in cases.REFERENCE_DIR.iterdir() if p.is_file() and p.suffix != ".py")
    assert {p.suffix for p in files} <= {".safetensors", ".json", ".md"}, [p.name for p in files]
    assert sum(p.stat().st_size for p in files) <= REFERENCE_BYTES_LIMIT
    for p in files:
        if p.suffix == ".safetensors":
            assert load_file(p), p.name   # safetensors holds tensors only: no code is run by loading


def test_normalizer_fitted_on_the_fixed_buffer_matches_exactly(inputs, frozen, tmp_path):
    got = cases.normalizer_outputs(inputs, tmp_path / "buffer.zarr")
    assert not _problems("normalizer", got, frozen["normalizer"])
    constant = {k: int((got[f"{k}_max"] - got[f"{k}_min"] < 1e-4).sum()) for k in cases.NORMALIZER_KEYS}
    assert bool(got["fitted"]) and constant == {"tcp_pose": 1, "wrench": 0, "action": 1}, \
        "the fixed buffer keeps one constant pose and one constant action component (the heights)"


def test_tactile_image_of_fixed_forces_matches_exactly_in_numpy_and_torch(inputs, frozen):
    got = cases.tactile_outputs(inputs)
    assert not _problems("tactile", got, frozen["tactile"])
    twin = tactile_image_torch(inputs["taxel_forces"])
    assert mismatch("tactile", "image", twin, frozen["tactile"]["image"]) is None


def test_scheduler_trajectories_match_the_reference(inputs, frozen):
    got = cases.scheduler_outputs(inputs)
    assert not _problems("schedulers", got, frozen["schedulers"])
    exact = [k for k in got if k.startswith(("ddim/", "add_noise", "squaredcos"))]
    assert len(exact) == 12 and all(torch.equal(got[k], frozen["schedulers"][k]) for k in exact)


def test_sampling_noise_is_the_noise_the_references_were_made_with(frozen):
    """If this fails, torch's generator changed: the policy references cannot match either."""
    assert mismatch("policy", "noise", cases.initial_noise(), frozen["policy"]["noise"]) is None


@pytest.mark.parametrize("case", cases.POLICY_CASES)
def test_predict_action_matches_the_reference(case, policy_runs, frozen, manifest):
    policy, actions, sums = policy_runs[case]
    recorded, config = manifest["cases"][case]["config"], cases.policy_config(policy)
    changed = {k: (v, config.get(k, "<missing>")) for k, v in recorded.items() if config.get(k) != v}
    assert not changed, f"the reference policy's constructor arguments changed (reference, now): {changed}"
    weights = manifest["weight_sums"][cases.weight_architecture(case)]
    assert weight_sums_mismatch(case, sums, weights) is None
    assert not _problems("policy", actions, {k: frozen["policy"][k] for k in actions})


def test_the_four_ablations_share_weights_and_differ_in_their_actions(policy_runs):
    sums = [policy_runs[case][2] for case in ABLATIONS]
    assert all(s == sums[0] for s in sums), "the four ablations are one architecture on one seed"
    got = {case: policy_runs[case][1][f"action/{case}"] for case in ABLATIONS}
    for a in ABLATIONS:
        for b in ABLATIONS:
            if a < b:   # what a policy sees moves its actions far beyond the tolerance
                assert float((got[a] - got[b]).abs().max()) > 100 * ACTION_ATOL, (a, b)


def test_a_changed_weight_or_input_fails_the_comparison(policy_runs, inputs, frozen):
    """The tolerance is tight enough to see a one-weight change and a small change of one
    taxel's force (each moves some action by 4e-5 .. 4e-4)."""
    policy, runs, _ = policy_runs["wrench_tactile"]
    actions, want = runs["action/wrench_tactile"], frozen["policy"]["action/wrench_tactile"]
    obs = cases.observations(inputs)
    w = policy.obs_encoder.tactile.trunk[0].weight
    with cases.one_thread(), torch.no_grad():
        w[0, 0, 0, 0] += 1e-3
        try:
            moved_weight = cases.policy_actions(policy, obs)
        finally:
            w[0, 0, 0, 0] -= 1e-3
        pressed = {k: v.clone() for k, v in obs.items()}
        pressed["tactile"][0, 1, 0, 10, 2] -= 0.05
        moved_input = cases.policy_actions(policy, pressed)
    assert mismatch("policy", "action/wrench_tactile", actions, want) is None
    assert mismatch("policy", "action/wrench_tactile", moved_weight, want) is not None
    assert mismatch("policy", "action/wrench_tactile", moved_input, want) is not None


def test_outputs_are_bitwise_identical_on_the_reference_platform(policy_runs, inputs, frozen, manifest):
    """Behaviour-preserving changes keep every bit: checked where the references were made (same
    torch, CPU capability and CPU model; one thread), skipped elsewhere."""
    here = cases.platform()
    other = {f: p for f, p in manifest["platforms"].items() if p != here}
    if other:
        file, there = next(iter(other.items()))
        pytest.skip(f"{file} references made on {there}, this is {here}: compared within tolerance only")
    got = {"schedulers": cases.scheduler_outputs(inputs), "policy": {"noise": cases.initial_noise()}}
    for case, (_, actions, sums) in policy_runs.items():
        got["policy"] |= actions
        assert sums == manifest["weight_sums"][cases.weight_architecture(case)], f"{case}: weights"
    bad = [m for f in got for k in got[f] if (m := bitwise_mismatch(f"{f}/{k}", got[f][k], frozen[f][k]))]
    assert not bad, bad


def test_regenerate_rewrites_the_committed_exact_references(tmp_path, frozen, capsys):
    assert regenerate.main(["--out", str(tmp_path), "--only", "tactile,normalizer"]) == 0
    for file in ("tactile", "normalizer"):
        assert not _problems(file, load_file(tmp_path / cases.OUTPUT_FILES[file]), frozen[file])
    assert "tactile: new file" in capsys.readouterr().out
    written = json.loads((tmp_path / cases.MANIFEST_FILE).read_text())
    assert set(written["platforms"]) == {"tactile", "normalizer"} and written["threads"] == 1
