"""int8 weight-only inference: the quantiser's exact values, the int8 product against the
dequantised matrix, the U-Net's int8 weight cache (inference only, follows updates, seeded
copies equal re-quantised ones), and sampled chunks close to fp32 on the same noise (normalised
action units; within 0.02 for the paper-size U-Net)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from forcediff.data.normalizer import Normalizer
from forcediff.data.synthetic import synthetic_episode
from forcediff.modalities import ABLATIONS
from forcediff.model.policy import DiffusionPolicy
from forcediff.model.quant import INT8_MAX, Int8Matrix, dequantize_int8, quantize_int8
from forcediff.model.unet import ConditionalUnet1D, MatmulConvTranspose1d, MatmulLinear
from forcediff.schema import OBS_KEYS

CHUNK_TOL = 0.02
"""Largest |int8 - fp32| of a sampled chunk of the paper-size U-Net, normalised action units
(the actions span [-1, 1]), with ``prediction_type="sample"`` (as ``scale=desk`` trains)."""
SMALL_CHUNK_TOL = 0.035
"""The same for the small U-Net [32, 64, 128] (narrower products: larger relative rounding;
measured 0.027 on 8 conditions, bf16 inference 0.018)."""


def test_quantize_int8_exact_values_zero_rows_and_requantisation():
    w = torch.tensor([[1.27, -0.635, 0.0, 0.3], [0.0, 0.0, 0.0, 0.0], [-2.54, 1.0, 0.01, 2.0]])
    q, s = quantize_int8(w, (1,))
    assert q.dtype == torch.int8 and s.shape == (3, 1)
    torch.testing.assert_close(s[:, 0], torch.tensor([0.01, 1.0, 0.02]))
    assert q.tolist() == [[127, -64, 0, 30], [0, 0, 0, 0], [-127, 50, 0, 100]]   # -63.5 rounds to even
    deq = dequantize_int8(q, s)
    assert ((deq - w).abs() <= s / 2 + 1e-7).all()
    q2, s2 = quantize_int8(deq, (1,))                          # dequantised -> the same integers
    assert torch.equal(q2, q)
    torch.testing.assert_close(s2, s, rtol=1e-6, atol=0)
    torch.manual_seed(0)
    big = torch.randn(64, 3, 5)
    qb, sb = quantize_int8(big, (1, 2))                        # one scale per output channel
    assert sb.shape == (64, 1, 1) and (qb.abs().amax(dim=(1, 2)) == INT8_MAX).all()
    assert torch.equal(quantize_int8(dequantize_int8(qb, sb), (1, 2))[0], qb)


@pytest.mark.parametrize("k", [40, 48, 160])                   # 40: padded to a multiple of 16
def test_int8_matrix_product_equals_the_dequantised_matrix_up_to_bf16_rounding(k):
    torch.manual_seed(k)
    w, x = torch.randn(24, k), torch.randn(5, k)
    mat = Int8Matrix.quantize(w)
    assert mat.shape == (24, k) and mat.q.shape[1] % 16 == 0
    ref = x.bfloat16().double() @ mat.dequantize(torch.float64).T    # the same bf16 inputs, exact sums
    y = mat.matmul(x)
    assert y.dtype == torch.float32
    torch.testing.assert_close(y.double(), ref, rtol=1e-2, atol=1e-2 * ref.abs().max().item())
    # and close to the fp32 product: int8 weights lose < 1/254 of each row's largest weight
    assert (y - x @ w.T).abs().max() < 0.03 * (x @ w.T).abs().max()


def test_int8_cache_is_inference_only_follows_updates_and_seeding_matches_requantisation():
    torch.manual_seed(3)
    lin = MatmulLinear(64, 32)
    lin.inference_dtype = torch.int8
    x = torch.randn(4, 64)
    with torch.no_grad():
        y8 = lin(x)
    assert isinstance(lin._cache, Int8Matrix)
    torch.testing.assert_close(y8, x @ lin.weight.t() + lin.bias, rtol=0.03, atol=0.03)
    assert torch.equal(lin(x), F.linear(x, lin.weight, lin.bias))      # grad on: the fp32 parameter
    first = lin._cache
    with torch.no_grad():
        lin.weight.mul_(2.0)
        lin(x)
    assert lin._cache is not first and torch.equal(lin._cache.q, first.q)   # x2: same ints, 2x scale
    torch.testing.assert_close(lin._cache.scale.float(), 2 * first.scale.float())
    # a transposed conv: one scale per (output channel, tap), as stored by an int8 export
    up = MatmulConvTranspose1d(16, 8, 4, stride=2, padding=1)
    up.inference_dtype = torch.int8
    q, s = quantize_int8(up.weight, (0,))
    with torch.no_grad():
        up.weight.copy_(dequantize_int8(q, s))
        up(torch.randn(1, 16, 4))
        rebuilt = up._cache
        up.seed_int8(q, s)
    assert up._cache is not rebuilt
    assert torch.equal(up._cache.q, rebuilt.q) and torch.equal(up._cache.scale, rebuilt.scale)
    with pytest.raises(ValueError, match="do not fit"):
        up.seed_int8(q[:8], s)


def _chunks(policy: DiffusionPolicy, cond: torch.Tensor) -> dict[str, torch.Tensor]:
    out = {}
    for dtype in ("float32", "int8"):
        policy.set_inference_dtype(dtype)
        out[dtype] = policy.conditional_sample(cond, torch.Generator().manual_seed(0))
    policy.set_inference_dtype("float32")
    return out


def _policy(down_dims, prediction_type: str) -> DiffusionPolicy:
    torch.manual_seed(0)
    policy = DiffusionPolicy(ABLATIONS["wrench_tactile"], down_dims=down_dims, crop_size=[64, 64],
                             use_tactile_encoder=False, prediction_type=prediction_type).eval()
    policy.set_normalizer(Normalizer().fit(synthetic_episode(64, seed=0)))
    return policy


def _drift(x: dict[str, torch.Tensor], dtype: str) -> float:
    return float((x[dtype] - x["float32"]).abs().max())


def test_int8_chunk_of_a_small_unet_stays_within_tolerance_of_fp32():
    policy = _policy([32, 64, 128], "sample")
    cond = torch.randn(4, policy.obs_encoder.output_dim, generator=torch.Generator().manual_seed(1))
    x = _chunks(policy, cond)
    assert 0 < _drift(x, "int8") < SMALL_CHUNK_TOL
    policy.set_inference_dtype("int8")
    assert isinstance(policy.unet.final[1]._cache, Int8Matrix)
    # predict_action runs with int8 weights end to end
    ep = synthetic_episode(8, seed=2)
    obs = {k: torch.from_numpy(ep[k][None, :2]) for k in OBS_KEYS}
    policy.set_inference_dtype("int8")
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert a.shape == (1, 8, 8) and torch.isfinite(a).all()
    with pytest.raises(ValueError, match="inference_dtype"):
        policy.set_inference_dtype("int4")


@pytest.mark.slow
def test_int8_chunk_of_the_paper_unet_stays_within_tolerance_of_fp32():
    policy = _policy([512, 1024, 2048], "sample")       # random weights, 250 M U-Net parameters
    cond = torch.randn(8, policy.obs_encoder.output_dim, generator=torch.Generator().manual_seed(1))
    x = _chunks(policy, cond)
    assert 0 < _drift(x, "int8") < CHUNK_TOL             # measured 0.016 (bf16 inference: 0.010)


def test_unet_int8_and_bf16_copies_coexist():
    torch.manual_seed(4)
    net = ConditionalUnet1D(8, 6, down_dims=[16, 32], n_groups=4)
    lin = net.final[1]
    x, cond = torch.randn(1, 8, 8), torch.randn(1, 6)
    with torch.no_grad():
        net.set_inference_dtype(torch.int8)
        y8 = net(x, torch.tensor([3]), cond)
        first = lin._cache
        net.set_inference_dtype(torch.bfloat16)
        net(x, torch.tensor([3]), cond)
        assert lin._cache.dtype == torch.bfloat16
        net.set_inference_dtype(torch.int8)
        assert lin._cache is first and torch.equal(net(x, torch.tensor([3]), cond), y8)
