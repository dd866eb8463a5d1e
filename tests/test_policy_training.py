"""A small policy overfits a toy dataset (loss falls 10x); bf16 inference of it stays near fp32."""

import pytest
import torch

from forcediff.data.normalizer import Normalizer
from forcediff.data.synthetic import synthetic_episode
from forcediff.model.policy import DiffusionPolicy
from forcediff.schema import OBS_KEYS

MODS = {"wrench": True, "tactile": True}


def toy_batch(ep, b):
    out = {k: torch.stack([torch.from_numpy(ep[k][i:i + 2]) for i in range(b)]) for k in OBS_KEYS}
    out["action"] = torch.stack([torch.from_numpy(ep["action"][i:i + 16]) for i in range(b)])
    return out


def eval_loss(policy, batch, repeats=8):
    """Mean loss over fixed noise/timestep draws (same seeds before and after training)."""
    was = policy.training
    torch.manual_seed(123)
    with torch.no_grad():
        loss = sum(policy.compute_loss(batch).item() for _ in range(repeats)) / repeats
    policy.train(was)
    return loss


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    ep = synthetic_episode(40, seed=11)
    policy = DiffusionPolicy(MODS, down_dims=[32, 64], crop_size=[16, 16], prediction_type="sample")
    policy.set_normalizer(Normalizer().fit(ep))
    batch = toy_batch(ep, 2)
    # every parameter trains, encoders included. Sample (x_0) prediction: the same network and
    # loss form, but it memorises 2 windows in ~100 steps (measured: 0.04x; 0.06x after 90, but
    # 0.12x after 80: fewer steps are not safe); epsilon prediction needs far more steps on CPU
    # (0.55x after 300), too slow for the default suite. 16 x 16 crops: each step 11 % cheaper
    # than 32 x 32, and the bf16 check below stays well inside its bound (0.002 m of 0.01).
    before = eval_loss(policy, batch)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    start = {n: p.detach().clone() for n, p in policy.obs_encoder.named_parameters()}
    for _ in range(100):
        loss = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    moved = [n for n, p in policy.obs_encoder.named_parameters() if not torch.equal(p, start[n])]
    assert any(n.startswith("camera") for n in moved) and any(n.startswith("tactile") for n in moved)
    return policy, batch, before, eval_loss(policy, batch)


def test_small_policy_overfits_toy_dataset_loss_falls_tenfold(trained):
    _, _, before, after = trained
    assert after < before / 10, f"loss {before:.4f} -> {after:.4f}"


def test_bf16_actions_of_trained_policy_stay_close_to_fp32_on_same_noise(trained):
    policy, batch, _, _ = trained
    policy.eval()
    obs = {k: batch[k] for k in OBS_KEYS}
    policy.set_inference_dtype("float32")
    a32 = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    policy.set_inference_dtype("bfloat16")
    a16 = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    policy.set_inference_dtype("float32")
    pos = (a16[..., :3] - a32[..., :3]).abs()
    # positions span ±0.3 m; bf16 (8-bit mantissa) weights move them by a few mm at most
    assert pos.max() < 0.01 and pos.mean() < 0.003, (pos.max(), pos.mean())
    assert (a16[..., 3:7] - a32[..., 3:7]).abs().max() < 0.02
