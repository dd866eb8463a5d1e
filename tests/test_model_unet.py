"""ConditionalUnet1D: matmul convs equal torch's, FiLM precompute is exact, bf16 cache follows updates."""

import pytest
import torch
import torch.nn.functional as F

from forcediff.model.unet import ConditionalUnet1D, MatmulConv1d, MatmulConvTranspose1d, MatmulLinear


@pytest.mark.parametrize("k,stride,pad", [(5, 1, 2), (3, 2, 1), (1, 1, 0)])
def test_matmul_conv1d_equals_torch_conv1d_forward_and_backward(k, stride, pad):
    torch.manual_seed(0)
    conv = MatmulConv1d(6, 10, k, stride=stride, padding=pad)
    x = torch.randn(3, 6, 16, requires_grad=True)
    y = conv(x)
    ref = F.conv1d(x, conv.weight, conv.bias, stride, pad)
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-6)
    g = torch.randn_like(y)
    gx, gw = torch.autograd.grad(y, (x, conv.weight), g)
    rx, rw = torch.autograd.grad(ref, (x, conv.weight), g)
    torch.testing.assert_close(gx, rx, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gw, rw, rtol=1e-5, atol=1e-5)


def test_matmul_conv_transpose1d_equals_torch():
    torch.manual_seed(1)
    up = MatmulConvTranspose1d(6, 5, 4, stride=2, padding=1)
    x = torch.randn(2, 6, 8)
    torch.testing.assert_close(up(x), F.conv_transpose1d(x, up.weight, up.bias, 2, 1), rtol=1e-5, atol=1e-6)
    assert up(x).shape == (2, 5, 16)


def test_unet_shapes_and_temporal_multiple():
    net = ConditionalUnet1D(8, 20, down_dims=[16, 32, 64])
    out = net(torch.randn(3, 16, 8), torch.tensor([0, 5, 99]), torch.randn(3, 20))
    assert out.shape == (3, 16, 8)
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(1, 10, 8), torch.tensor([1]), torch.randn(1, 20))
    with pytest.raises(ValueError, match="n_groups"):
        ConditionalUnet1D(8, 20, down_dims=[12, 32])


@pytest.mark.parametrize("d", [[64, 128, 256], [32, 64, 128]])
def test_unet_parameter_count_matches_closed_form(d):
    """Count the U-Net's parameters by hand (independent of the module code); at d = [512, 1024,
    2048] the same formula gives the paper scale's 252,221,576 (checked in the benchmark)."""
    a, e, k = 8, 128, 5
    cond = e + 156

    def conv(ci, co, kk):
        return ci * co * kk + co

    def res(ci, co):
        return conv(ci, co, k) + 2 * co + conv(co, co, k) + 2 * co + cond * 2 * co + 2 * co + (
            conv(ci, co, 1) if ci != co else 0)

    total = e * 4 * e + 4 * e + 4 * e * e + e                   # step MLP
    widths = [a] + d
    for i in range(3):
        total += res(widths[i], d[i]) + res(d[i], d[i]) + (conv(d[i], d[i], 3) if i < 2 else 0)
    total += 2 * res(d[2], d[2])
    for i in (2, 1):
        total += res(2 * d[i], d[i - 1]) + res(d[i - 1], d[i - 1]) + d[i - 1] * d[i - 1] * 4 + d[i - 1]
    total += conv(d[0], d[0], k) + 2 * d[0] + conv(d[0], a, 1)
    net = ConditionalUnet1D(a, 156, d)
    assert sum(p.numel() for p in net.parameters()) == total


def test_precomputed_film_equals_stepwise_conditioning():
    torch.manual_seed(2)
    net = ConditionalUnet1D(8, 12, down_dims=[16, 32]).eval()
    cond, x = torch.randn(2, 12), torch.randn(2, 16, 8)
    steps = torch.tensor([90, 40, 0])
    films = net.film_params(steps, cond)
    with torch.no_grad():
        for k, t in enumerate(steps.tolist()):
            a = net(x, torch.full((2,), t), cond)
            b = net(x, None, None, film=[f[k] for f in films])
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_bf16_weight_cache_is_used_only_without_grad_and_follows_weight_updates():
    torch.manual_seed(3)
    lin = MatmulLinear(64, 32)
    lin.inference_dtype = torch.bfloat16
    x = torch.randn(4, 64)
    with torch.no_grad():
        y16 = lin(x)
    assert lin._cache.dtype == torch.bfloat16
    torch.testing.assert_close(y16, x @ lin.weight.t() + lin.bias, rtol=0.03, atol=0.03)
    assert torch.equal(lin(x), F.linear(x, lin.weight, lin.bias))      # grad on: fp32 parameter
    with torch.no_grad():
        lin.weight.mul_(2.0)                                            # an optimiser/EMA update
        y2 = lin(x)
    torch.testing.assert_close(y2, x @ (lin.weight.t()) + lin.bias, rtol=0.03, atol=0.05)


def test_weight_cache_survives_dtype_switches_and_is_rebuilt_only_on_weight_change():
    torch.manual_seed(4)
    net = ConditionalUnet1D(8, 6, down_dims=[16, 32], n_groups=4)
    lin = net.final[1]
    x, cond = torch.randn(1, 8, 8), torch.randn(1, 6)
    net.set_inference_dtype(torch.bfloat16)
    with torch.no_grad():
        y_bf16 = net(x, torch.tensor([3]), cond)
        first = lin._cache
        net.set_inference_dtype(None)                       # fp32: the parameter, no copy
        y_fp32 = net(x, torch.tensor([3]), cond)
        assert lin._cache is None
        net.set_inference_dtype(torch.bfloat16)             # back: the same copy, not a rebuild
        assert lin._cache is first
        assert torch.equal(net(x, torch.tensor([3]), cond), y_bf16)
        lin.weight.add_(1.0)                                # an update: rebuilt from the new weight
        net(x, torch.tensor([3]), cond)
        assert lin._cache is not first
        assert torch.equal(lin._cache, lin.weight.reshape(lin.weight.shape[0], -1).bfloat16())
    assert not torch.equal(y_bf16, y_fp32)
    net.release_inference_cache()
    assert lin._cache is None


def test_split_film_equals_the_joint_product_and_int8_blocks_keep_the_joint_path():
    torch.manual_seed(5)
    net = ConditionalUnet1D(8, 300, down_dims=[32, 64]).eval()
    cond, steps = torch.randn(3, 300), torch.tensor([900, 500, 100, 0])
    with torch.no_grad():
        split = net.film_params(steps, cond)
        ConditionalUnet1D.split_film = False
        try:
            joint = net.film_params(steps, cond)
        finally:
            ConditionalUnet1D.split_film = True
        assert len(split) == len(joint) == len(net._blocks())
        for a, b in zip(split, joint):
            assert a.shape == b.shape == (4, 3, b.shape[-1])
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        net.set_inference_dtype(torch.int8)      # no plain matrix to split: the joint product
        q = net.film_params(steps, cond)
        x = torch.randn(3, 16, 8)
        for k, t in enumerate(steps.tolist()):
            torch.testing.assert_close(net(x, None, None, film=[f[k] for f in q]),
                                       net(x, torch.full((3,), t), cond), rtol=1e-5, atol=1e-5)
