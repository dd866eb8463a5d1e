"""Mish by one exp against torch's mish kernel (the oracle), and when each path runs."""

import pytest
import torch
import torch.nn.functional as F

from forcediff.model.activations import FAST_MISH_MIN_NUMEL, Mish, mish_by_exp
from forcediff.model.unet import ConditionalUnet1D


def test_mish_by_exp_equals_torch_mish_to_float_rounding():
    x = torch.cat([torch.linspace(-120, 120, 200_001),
                   torch.tensor([0.0, -0.0, 1e-30, -1e-30, 19.999, 20.0, 20.001, 44.5, 88.0, 1e30, -1e30])])
    got, want = mish_by_exp(x), F.mish(x)
    torch.testing.assert_close(got, want, rtol=3e-7, atol=1e-7)
    ends = torch.tensor([float("inf"), float("-inf")])
    assert mish_by_exp(ends)[0] == float("inf")
    assert torch.isnan(mish_by_exp(ends)[1]) and torch.isnan(F.mish(ends)[1])   # as torch's


def test_module_takes_the_fast_path_only_at_inference_on_large_fp32_tensors(monkeypatch):
    m = Mish()
    big = torch.randn(16, 512, 4) * 4      # 32768 elements: a batch-16 U-Net activation
    small = torch.randn(1, 512, 4) * 4     # 2048: batch 1
    assert big.numel() >= FAST_MISH_MIN_NUMEL > small.numel()
    with torch.no_grad():
        assert torch.equal(m(big), mish_by_exp(big)) and not torch.equal(m(big), F.mish(big))
        assert torch.equal(m(small), F.mish(small))
        assert torch.equal(m(big.double()), F.mish(big.double()))
        monkeypatch.setattr(Mish, "fast_enabled", False)
        assert torch.equal(m(big), F.mish(big))
    monkeypatch.setattr(Mish, "fast_enabled", True)
    x = big.clone().requires_grad_(True)
    y = m(x)                                # training: torch's kernel and its backward
    assert torch.equal(y.detach(), F.mish(big))
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


@pytest.mark.parametrize("batch", [1, 16])
def test_unet_output_with_and_without_the_fast_mish(monkeypatch, batch):
    torch.manual_seed(0)
    net = ConditionalUnet1D(8, 64, down_dims=(64, 128, 256)).eval()
    x, t, g = torch.randn(batch, 16, 8), torch.full((batch,), 7), torch.randn(batch, 64)
    with torch.no_grad():
        fast = net(x, t, g)
        monkeypatch.setattr(Mish, "fast_enabled", False)
        plain = net(x, t, g)
    torch.testing.assert_close(fast, plain, rtol=0, atol=2e-5)
    assert torch.equal(fast, plain) == (batch == 1)   # batch 1's tensors stay on torch's kernel
