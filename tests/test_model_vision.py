"""ResNet-18 encoders: GroupNorm default, pretrained path (local state dict), tactile strides, crops."""

import pytest
import torch
import torchvision
from torch import nn

from forcediff.model.vision import IMAGENET_MEAN, IMAGENET_STD, ResNet18Encoder, crop_images


def test_default_encoder_is_resnet18_with_groupnorm_of_channels_over_16():
    enc = ResNet18Encoder((116, 116))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    gns = [m for m in enc.modules() if isinstance(m, nn.GroupNorm)]
    assert len(gns) == 20 and all(m.num_groups == m.num_channels // 16 for m in gns)
    ref = torchvision.models.resnet18()
    conv_shapes = [m.weight.shape for m in enc.modules() if isinstance(m, nn.Conv2d)]
    assert conv_shapes == [m.weight.shape for m in ref.modules() if isinstance(m, nn.Conv2d)]
    assert enc(torch.rand(2, 3, 116, 116)).shape == (2, 512)


def test_pretrained_path_loads_torchvision_state_dict_keeps_batchnorm_and_applies_imagenet_stats(tmp_path):
    torch.manual_seed(0)
    ref = torchvision.models.resnet18().eval()
    for m in ref.modules():                      # non-trivial BN statistics
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    enc = ResNet18Encoder((64, 64), pretrained=True, pretrained_path=str(path), channels_last=False).eval()
    assert sum(isinstance(m, nn.BatchNorm2d) for m in enc.modules()) == 20
    x = torch.rand(2, 3, 64, 64)
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    ref.fc = nn.Identity()
    with torch.no_grad():
        torch.testing.assert_close(enc(x), ref((x - mean) / std), rtol=1e-5, atol=1e-5)
    # a [-1, 1] (tactile) input is mapped to [0, 1] before the ImageNet statistics
    enc_sym = ResNet18Encoder((64, 64), pretrained=True, pretrained_path=str(path), input_range="symmetric",
                              channels_last=False).eval()
    with torch.no_grad():
        torch.testing.assert_close(enc_sym(2 * x - 1), ref((x - mean) / std), rtol=1e-5, atol=1e-5)


def test_pretrained_without_file_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="pretrained_path"):
        ResNet18Encoder(pretrained=True, pretrained_path=str(tmp_path / "nope.pth"))
    torch.save({"conv1.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises((ValueError, RuntimeError)):
        ResNet18Encoder(pretrained=True, pretrained_path=str(tmp_path / "bad.pth"))


def test_tactile_20x5_reaches_a_1x1_map_through_the_documented_strides():
    enc = ResNet18Encoder((20, 5), channels_last=False)
    sizes, x = [], torch.zeros(2, 3, 20, 5)
    for layer in enc.trunk:
        x = layer(x)
        sizes.append(tuple(x.shape[-2:]))
    # conv1, norm, relu, maxpool, layer1..4
    assert sizes == [(10, 3), (10, 3), (10, 3), (5, 2), (5, 2), (3, 1), (2, 1), (1, 1)]
    up = ResNet18Encoder((20, 5), upsample_to=(80, 20), channels_last=False)
    big = torch.nn.functional.interpolate(torch.zeros(2, 3, 20, 5), size=(80, 20))
    assert up.trunk(big).shape[-2:] == (3, 1)
    assert up(torch.rand(2, 3, 20, 5)).shape == (2, 512)


def test_spatial_softmax_pool_gives_two_coordinates_per_keypoint():
    enc = ResNet18Encoder((116, 116), pool="spatial_softmax", num_keypoints=32)
    out = enc(torch.rand(3, 3, 116, 116))
    assert enc.feature_dim == 64 and out.shape == (3, 64) and (out >= 0).all()


def test_centre_and_random_crops_are_exact_windows():
    x = torch.arange(2 * 3 * 10 * 12, dtype=torch.float32).reshape(2, 3, 10, 12)
    assert torch.equal(crop_images(x, (6, 8), random=False), x[:, :, 2:8, 2:10])
    g = torch.Generator().manual_seed(0)
    out = crop_images(x, (6, 8), random=True, generator=g)
    for i in range(2):
        top, left = divmod(int(out[i, 0, 0, 0].item()) % 120, 12)
        assert torch.equal(out[i], x[i, :, top:top + 6, left:left + 8])
    with pytest.raises(ValueError, match="larger than the image"):
        crop_images(x, (11, 8), random=False)


def test_camera_resize_feeds_the_encoder_the_2x2_block_means_before_the_centre_crop():
    """camera_resize=[64, 64]: the encoder sees the 128x128 image averaged over 2x2 blocks, then
    the crop; an encoder without resize fed those block means by hand gives identical features."""
    from forcediff.model.obs_encoder import ObsEncoder

    mods = {"wrench": True, "tactile": True}
    torch.manual_seed(0)
    resized = ObsEncoder(mods, crop_size=(58, 58), camera_resize=(64, 64), use_tactile_encoder=False).eval()
    plain = ObsEncoder(mods, crop_size=(58, 58), use_tactile_encoder=False).eval()
    plain.load_state_dict(resized.state_dict())
    g = torch.Generator().manual_seed(1)
    nobs = {"camera": torch.rand(2, 2, 3, 128, 128, generator=g), "tactile": torch.zeros(2, 2, 3, 20, 5),
            "tcp_pose": torch.rand(2, 2, 7, generator=g), "wrench": torch.rand(2, 2, 6, generator=g),
            "pressure": torch.ones(2, 2, 1)}
    blocks = nobs["camera"].reshape(2, 2, 3, 64, 2, 64, 2).mean(dim=(4, 6))    # the oracle: 2x2 means
    with torch.no_grad():
        torch.testing.assert_close(resized(nobs), plain({**nobs, "camera": blocks}), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="after camera_resize"):
        ObsEncoder(mods, crop_size=(116, 116), camera_resize=(64, 64))
