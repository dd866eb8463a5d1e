"""SmallMapConv2d: the dense-product path for tiny maps against the plain convolution."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from forcediff.model.small_conv import SmallMapConv2d, dense_is_cheaper, use_small_map_convs
from forcediff.model.vision import ResNet18Encoder


@pytest.mark.parametrize("c_in,c_out,k,stride,pad,h,w,bias", [
    (32, 48, 3, 1, 1, 2, 2, False),     # the camera's layer4 at the desk crop
    (32, 32, 3, 1, 1, 1, 1, False),     # the tactile layer4
    (16, 24, 3, 1, 1, 2, 1, True),
    (16, 16, 3, 1, 1, 3, 1, False),
    (16, 32, 3, 2, 1, 2, 1, False),     # stride 2 down to 1x1
    (8, 8, 5, 1, 2, 3, 2, True),
])
def test_dense_path_matches_plain_convolution(c_in, c_out, k, stride, pad, h, w, bias):
    torch.manual_seed(0)
    conv = SmallMapConv2d(c_in, c_out, k, stride=stride, padding=pad, bias=bias)
    for channels_last in (False, True):
        x = torch.randn(5, c_in, h, w)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        ref = F.conv2d(x, conv.weight, conv.bias, stride, pad)
        conv.release_dense_cache()
        with torch.no_grad():
            got = conv(x)
        assert conv.__dict__.get("_dense_cache"), "the dense path was not taken"
        assert got.shape == ref.shape
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("c_in,c_out,k,stride,pad,h,w,bias", [
    (16, 24, 3, 1, 1, 2, 2, True),      # the camera's layer4 at the desk crop
    (16, 16, 3, 1, 1, 1, 1, False),     # the tactile layer4
    (8, 12, 3, 2, 1, 2, 1, False),      # stride 2 down to 1x1
    (8, 8, 3, 1, 1, 3, 1, True),
])
def test_dense_path_in_training_gives_the_convolutions_outputs_and_gradients(c_in, c_out, k, stride, pad,
                                                                             h, w, bias):
    torch.manual_seed(3)
    conv = SmallMapConv2d(c_in, c_out, k, stride=stride, padding=pad, bias=bias).double()
    x = torch.randn(4, c_in, h, w, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn_like(F.conv2d(x, conv.weight, conv.bias, stride, pad))
    params = [x, conv.weight] + ([conv.bias] if bias else [])
    ref = F.conv2d(x, conv.weight, conv.bias, stride, pad)
    ref_grads = torch.autograd.grad((ref * upstream).sum(), params)
    calls = []
    orig = SmallMapConv2d._build_dense
    SmallMapConv2d._build_dense = lambda self, *a: calls.append(a[0].requires_grad) or orig(self, *a)
    try:
        got = conv(x)
    finally:
        SmallMapConv2d._build_dense = orig
    assert calls == [True] and not conv.__dict__.get("_dense_cache")   # built from the weight, not cached
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    for g, r in zip(torch.autograd.grad((got * upstream).sum(), params), ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-12, atol=1e-12)


def test_large_maps_autocast_training_and_the_switch_take_the_plain_path():
    torch.manual_seed(1)
    conv = SmallMapConv2d(8, 8, 3, padding=1)
    x = torch.randn(2, 8, 4, 4)          # 16 pixels > 9 / 2: no gain
    with torch.no_grad():
        torch.testing.assert_close(conv(x), F.conv2d(x, conv.weight, conv.bias, 1, 1), rtol=0, atol=0)
    assert not conv.__dict__.get("_dense_cache")
    small = torch.randn(2, 8, 2, 2, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not conv._use_dense(small)         # bf16 training keeps the plain convolution
    assert conv._use_dense(small)
    SmallMapConv2d.dense_enabled = False
    try:
        with torch.no_grad():
            conv(small)
        assert not conv.__dict__.get("_dense_cache")
    finally:
        SmallMapConv2d.dense_enabled = True
    assert dense_is_cheaper((3, 3), 2, 2) and not dense_is_cheaper((3, 3), 4, 4)
    assert not dense_is_cheaper((1, 1), 1, 1)


def test_dense_matrix_follows_weight_updates():
    torch.manual_seed(2)
    conv = SmallMapConv2d(8, 8, 3, padding=1)
    x = torch.randn(3, 8, 2, 2)
    with torch.no_grad():
        conv(x)
        conv.weight.mul_(-2.0)            # an optimiser / EMA update in place
        got = conv(x)
    torch.testing.assert_close(got, F.conv2d(x, conv.weight, conv.bias, 1, 1), rtol=1e-5, atol=1e-5)


def test_replacement_keeps_parameters_and_state_dict():
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1),
                        nn.Sequential(nn.ReLU(), nn.Conv2d(4, 4, 1, bias=False)))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    use_small_map_convs(net)
    assert isinstance(net[0], SmallMapConv2d) and isinstance(net[1][1], SmallMapConv2d)
    after = net.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


def test_encoder_construction_draws_the_same_random_numbers_as_torchvision():
    """The swap re-initialises nothing: a seeded encoder has torchvision's weights and the
    random stream after it is where it would be without the swap."""
    import torchvision

    from forcediff.model.vision import replace_batchnorm_with_groupnorm

    torch.manual_seed(7)
    enc = ResNet18Encoder(input_size=(58, 58))
    after = torch.rand(3)
    torch.manual_seed(7)
    ref = replace_batchnorm_with_groupnorm(torchvision.models.resnet18(weights=None))
    ref_after = torch.rand(3)
    assert torch.equal(after, ref_after)
    torch.testing.assert_close(enc.trunk[0].weight, ref.conv1.weight, rtol=0, atol=0)


@pytest.mark.parametrize("size,upsample", [((58, 58), None), ((20, 5), None)])
def test_resnet_encoder_inference_equals_the_plain_path(size, upsample):
    torch.manual_seed(3)
    enc = ResNet18Encoder(input_size=size, upsample_to=upsample).eval()
    x = torch.rand(4, 3, *size)
    with torch.no_grad():
        fast = enc(x)
        SmallMapConv2d.dense_enabled = False
        try:
            plain = enc(x)
        finally:
            SmallMapConv2d.dense_enabled = True
    n_dense = sum(bool(m.__dict__.get("_dense_cache")) for m in enc.modules()
                  if isinstance(m, SmallMapConv2d))
    assert n_dense >= 3                   # layer4's 3x3 convolutions on the tiny maps
    torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-5)
