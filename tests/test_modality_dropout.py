"""Modality dropout (``+ablation=dropout``): per-sample masks in training, the mask input of the
network, evaluation under a named mask (``eval.py mask=NAME``) and the paper's four policies
unchanged."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import compose_train_config
from test_policy import obs_batch, train_batch

from forcediff.data.normalizer import Normalizer
from forcediff.data.synthetic import synthetic_episode
from forcediff.modalities import (
    ABLATIONS,
    DROPOUT_ABLATION,
    DROPOUT_P,
    MASKABLE,
    check_dropout,
    policy_name,
)
from forcediff.model.obs_encoder import draw_visible
from forcediff.model.policy import DiffusionPolicy
from forcediff.workspace.config import ConfigError, validate_config

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(down_dims=[16, 32], crop_size=[64, 64])
# compute_loss of each ablation's TINY policy (torch.manual_seed(0) before building, 7 before the
# loss, batch of 4 windows of synthetic_episode(64, seed=3), 1 thread), measured before modality
# dropout existed: the four policies must train exactly as they did.
GOLDEN_LOSS = {
    "baseline": 1.0133476257324219,
    "wrench": 1.0163295269012451,
    "tactile": 1.0075807571411133,
    "wrench_tactile": 1.0068784952163696,
}


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(64, seed=3)


@pytest.fixture(scope="module")
def normalizer(episode):
    return Normalizer().fit(episode)


@pytest.fixture(scope="module")
def dropout_policy(normalizer):
    torch.manual_seed(0)
    p = DiffusionPolicy(
        ABLATIONS["wrench_tactile"],
        mask_input=True,
        down_dims=[16, 32],
        crop_size=[32, 32],
        num_inference_steps=2,
    )
    p.set_normalizer(normalizer)
    return p.eval()


def test_the_four_policies_train_exactly_as_before(episode, normalizer):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name, mods in ABLATIONS.items():
            torch.manual_seed(0)
            p = DiffusionPolicy(mods, **TINY)
            p.set_normalizer(normalizer)
            p.train()
            assert not p.mask_input and p.obs_encoder.frame_dim == 512 + 512 + 14
            batch = train_batch(episode, b=4)
            for dropout in (None, {"wrench": 0.0, "tactile": 0.0}):  # off: nothing drawn
                torch.manual_seed(7)
                loss = p.compute_loss(batch, modality_dropout=dropout)
                assert loss.item() == pytest.approx(GOLDEN_LOSS[name], rel=1e-6, abs=0), name
    finally:
        torch.set_num_threads(threads)


def test_check_dropout_off_values_and_errors():
    assert check_dropout(None) is None and check_dropout({"wrench": 0, "tactile": 0.0}) is None
    assert check_dropout({}) is None
    assert check_dropout({"tactile": 0.25}) == {"wrench": 0.0, "tactile": 0.25}
    for bad, msg in (
        ({"camera": 0.5}, "unknown modality 'camera'"),
        ({"wrench": 1.5}, r"modality_dropout.wrench"),
        ({"tactile": -0.1}, "tactile"),
        ({"wrench": "half"}, "wrench"),
        ({"wrench": True}, "wrench"),
    ):
        with pytest.raises(ValueError, match=msg):
            check_dropout(bad)


def test_dropout_frequency_matches_a_brute_force_loop_on_the_same_generator():
    p = {"wrench": 0.3, "tactile": 0.7}
    n = 20_000
    visible = draw_visible(p, n, torch.Generator().manual_seed(11))
    g = torch.Generator().manual_seed(11)
    hidden = {k: 0 for k in MASKABLE}
    for _ in range(n):  # one sample at a time: the same uniforms in the same order
        u = torch.rand(len(MASKABLE), generator=g)
        for j, k in enumerate(MASKABLE):
            hidden[k] += bool(u[j] < p[k])
    for j, k in enumerate(MASKABLE):
        assert int((~visible[:, j]).sum()) == hidden[k]
        assert abs(hidden[k] / n - p[k]) < 4 * (p[k] * (1 - p[k]) / n) ** 0.5  # ≈ p
    both = int((~visible).all(dim=1).sum())  # independent: both hidden ≈ p_w * p_t
    assert abs(both / n - 0.21) < 0.02
    assert draw_visible(None, 5) is None and draw_visible({"wrench": 0, "tactile": 0}, 5) is None


def test_per_sample_masks_are_applied_as_drawn(dropout_policy, episode):
    enc = dropout_policy.obs_encoder
    nobs = dropout_policy.normalize_obs(obs_batch(episode, b=3))
    visible = torch.tensor([[True, False], [False, True], [False, False]])
    out = enc.apply_masks(nobs, None, visible)
    for j, k in enumerate(MASKABLE):
        for b in range(3):
            want = nobs[k][b] if visible[b, j] else torch.zeros_like(nobs[k][b])
            assert torch.equal(out[k][b], want), (k, b)
    # the build / evaluation mask still hides a modality in every sample
    out = enc.apply_masks(nobs, {"wrench": False, "tactile": True}, visible)
    assert not out["wrench"].any() and torch.equal(out["tactile"][1], nobs["tactile"][1])
    # the mask input: the applied mask, per frame, at the end of each frame's feature
    cond = enc(nobs, {"wrench": True, "tactile": False}, visible).reshape(3, 2, enc.frame_dim)
    assert torch.equal(
        cond[..., -2:], torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])[:, None].expand(3, 2, 2)
    )


def act(policy, obs, seed=0):
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("mask", list(ABLATIONS))
def test_hidden_input_has_no_effect_under_its_mask(dropout_policy, episode, mask):
    obs = obs_batch(episode)
    dropout_policy.set_eval_modalities(ABLATIONS[mask])
    try:
        base = act(dropout_policy, obs)
        for key in MASKABLE:
            changed = dict(obs)
            changed[key] = obs[key] + 3.0 * torch.randn(
                obs[key].shape, generator=torch.Generator().manual_seed(1)
            )
            assert torch.equal(act(dropout_policy, changed), base) != ABLATIONS[mask][key], (mask, key)
    finally:
        dropout_policy.set_eval_modalities(None)


def test_the_mask_input_alone_changes_the_output(dropout_policy, episode):
    """Inputs already zero, so the two masks differ only in the mask features: the condition
    differs there alone, and so do the sampled actions."""
    enc = dropout_policy.obs_encoder
    nobs = dropout_policy.normalize_obs(obs_batch(episode))
    nobs = {**nobs, "wrench": torch.zeros_like(nobs["wrench"]), "tactile": torch.zeros_like(nobs["tactile"])}
    with torch.no_grad():
        full = enc(nobs, ABLATIONS["wrench_tactile"])
        none = enc(nobs, ABLATIONS["baseline"])
    diff = (full != none).reshape(2, 2, enc.frame_dim).any(dim=(0, 1)).nonzero().flatten().tolist()
    assert diff == [enc.frame_dim - 2, enc.frame_dim - 1]
    a = dropout_policy.conditional_sample(full, torch.Generator().manual_seed(0))
    b = dropout_policy.conditional_sample(none, torch.Generator().manual_seed(0))
    assert not torch.allclose(a, b)


def test_training_loss_hides_what_dropout_draws(dropout_policy, episode):
    batch = train_batch(episode, b=4)
    changed = {**batch, "tactile": batch["tactile"] - 2.0, "wrench": batch["wrench"] + 5.0}

    def loss(b, p):
        torch.manual_seed(5)
        return dropout_policy.compute_loss(b, modality_dropout=p)

    all_hidden = {"wrench": 1.0, "tactile": 1.0}
    assert torch.equal(loss(batch, all_hidden), loss(changed, all_hidden))  # every sample: both hidden
    assert not torch.equal(
        loss(batch, {"wrench": 1.0, "tactile": 0.0}), loss(changed, {"wrench": 1.0, "tactile": 0.0})
    )
    assert not torch.equal(loss(batch, None), loss(batch, all_hidden))  # the mask input sees it


def test_dropout_ablation_composes_at_every_scale_and_validates_p():
    for scale in ("smoke", "desk", "test"):
        cfg = compose_train_config([f"+ablation={DROPOUT_ABLATION}", f"scale={scale}"])
        c = validate_config(cfg)
        assert cfg.policy.mask_input is True and c.modalities.wrench and c.modalities.tactile
        assert c.training.modality_dropout.as_dict() == DROPOUT_P
    base = validate_config(compose_train_config(["+ablation=wrench_tactile", "scale=desk"]))
    assert base.training.modality_dropout.as_dict() == {"wrench": 0.0, "tactile": 0.0}
    assert compose_train_config(["+ablation=wrench_tactile"]).policy.mask_input is False
    for ov, msg in (
        (["training.modality_dropout.wrench=1.5"], "modality_dropout.wrench`: must be a probability"),
        (["training.modality_dropout.tactile=-0.1"], "modality_dropout.tactile"),
        (["modalities.tactile=false"], "never sees tactile"),
    ):
        with pytest.raises(ConfigError, match=msg):
            validate_config(compose_train_config([f"+ablation={DROPOUT_ABLATION}", *ov]))


def test_policy_names_and_eval_masks_by_name():
    from forcediff.workspace.evaluate import EvaluationError, eval_modalities

    both = ABLATIONS["wrench_tactile"]
    assert policy_name(both, ABLATIONS["tactile"], mask_input=True) == "dropout:tactile"
    assert policy_name(both, None, mask_input=True) == "dropout:wrench_tactile"
    assert policy_name(both, ABLATIONS["tactile"]) == "wrench_tactile"  # dedicated: its own name
    assert eval_modalities("wrench") == ABLATIONS["wrench"] and eval_modalities(None, None) is None
    assert eval_modalities(None, {"wrench": False, "tactile": True}) == ABLATIONS["tactile"]
    with pytest.raises(EvaluationError, match="unknown; choose one of baseline, wrench"):
        eval_modalities("camera")
    with pytest.raises(EvaluationError, match="not both"):
        eval_modalities("tactile", {"wrench": True, "tactile": False})


def test_a_checkpoint_with_a_mask_input_is_named_by_its_evaluation_mask(tmp_path):
    from forcediff.workspace.checkpoint import save_checkpoint
    from forcediff.workspace.evaluate import checkpoint_jobs, eval_modalities

    cks = {}
    for name, block in (("dropout", "policy:\n  mask_input: true\n"), ("dedicated", "policy: {}\n")):
        cks[name] = tmp_path / f"{name}.pt"
        save_checkpoint(
            {
                "config_yaml": block,
                "modalities": dict(ABLATIONS["wrench_tactile"]),
                "model": {},
                "shapes": {},
                "progress": {"epoch": 1},
            },
            cks[name],
        )
    for mask in ABLATIONS:
        job = checkpoint_jobs([str(cks["dropout"])], tmp_path / mask, modalities=eval_modalities(mask))[0]
        assert job.name == f"dropout:{mask}" and job.meta["eval_modalities"] == ABLATIONS[mask]
        assert job.agent["modalities"] == ABLATIONS[mask]  # what set_eval_modalities receives
    assert checkpoint_jobs([str(cks["dropout"])], tmp_path / "x")[0].name == "dropout:wrench_tactile"
    job = checkpoint_jobs([str(cks["dedicated"])], tmp_path / "y", modalities=eval_modalities("tactile"))[0]
    assert job.name == "wrench_tactile"


@pytest.fixture(scope="module")
def dropout_run(tmp_path_factory):
    """``+ablation=dropout scale=test`` trained by train.py's code path on a synthetic buffer."""
    from forcediff.data.synthetic import make_synthetic_buffer
    from forcediff.workspace.train import train

    d = tmp_path_factory.mktemp("dropout")
    make_synthetic_buffer(d / "buf.zarr", 3, 30)
    train(
        compose_train_config(
            [
                f"+ablation={DROPOUT_ABLATION}",
                "scale=test",
                f"task.dataset_path={d / 'buf.zarr'}",
                f"run_dir={d / 'run'}",
            ]
        )
    )
    return d / "run"


@pytest.mark.slow  # train.py's code path writes ~100 MB checkpoints and exports: minutes on a loaded machine
def test_trained_dropout_policy_rebuilds_with_its_mask_input_and_evaluates_under_a_mask(
    dropout_run, tmp_path
):
    import forcediff
    from forcediff.workspace.evaluate import checkpoint_jobs, eval_modalities, evaluate

    assert json.loads((dropout_run / "summary.json").read_text())["ablation"] == DROPOUT_ABLATION
    for ck in (dropout_run / "checkpoints" / "latest.pt", dropout_run / "checkpoints" / "best"):
        policy = forcediff.load_policy(ck)
        assert policy.mask_input and policy.obs_encoder.frame_dim == 512 + 512 + 14 + 2
    jobs = checkpoint_jobs(
        [str(dropout_run / "checkpoints" / "best")], tmp_path, modalities=eval_modalities("tactile")
    )
    assert jobs[0].name == "dropout:tactile" and jobs[0].meta["eval_modalities"] == ABLATIONS["tactile"]
    s = evaluate(jobs, 1, tmp_path, workers=1, max_steps=4, n_videos=0, progress=False)["dropout:tactile"]
    assert s["n"] == 1 and s["policy"] == "dropout:tactile"


@pytest.mark.slow
def test_eval_cli_mask_tactile_on_the_dropout_policy(dropout_run, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    args = [
        sys.executable,
        str(ROOT / "eval.py"),
        f"checkpoint={dropout_run / 'checkpoints' / 'best'}",
        "n_scenes=1",
        "max_steps=6",
        "workers=1",
        "n_videos=0",
        f"out={tmp_path / 'ev'}",
    ]
    r = subprocess.run([*args, "mask=tactile"], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((tmp_path / "ev" / "summary.json").read_text())["policy"] == "dropout:tactile"
    assert "dropout:tactile: " in r.stdout + r.stderr
    for bad, msg in (
        ("mask=camera", "unknown; choose one of"),
        ("modalities={wrench: true, tactile: false}", "not both"),
    ):
        extra = [bad] if bad.startswith("mask") else ["mask=tactile", bad]
        r = subprocess.run([*args, *extra], env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode != 0 and msg in r.stdout + r.stderr, (bad, r.stderr[-2000:])
