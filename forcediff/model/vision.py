"""ResNet-18 image encoders for the eye-in-hand camera and the 20x5 tactile image.

Both are a ResNet-18 laid out like torchvision's (:mod:`forcediff.model.resnet`: the same
state dict, initialisation and arithmetic, without importing torchvision) with the classifier
removed (``fc``), ending in either global average pooling (a 512-d feature, the default) or a
spatial soft-argmax over learned keypoints (Diffusion Policy / LeRobot's variant: 2 x
num_keypoints coordinates through Linear + ReLU).

Normalisation layers — a departure from the paper
-------------------------------------------------
The paper used an ImageNet-pretrained ResNet-18. Nothing can be downloaded at run time here,
so the default is **random initialisation with every BatchNorm replaced by GroupNorm**
(groups = channels // 16), as Diffusion Policy trains its encoders (GroupNorm is also
indifferent to batch size and to EMA averaging). ``pretrained="sim"`` loads the GroupNorm
trunk that ``forcediff-pretrain`` trained on simulated frames (:mod:`forcediff.model.pretrained`:
safetensors + JSON, digest-checked; the input is fed as without pretraining).
``pretrained="imagenet"`` (or ``True``) loads ImageNet weights from ``pretrained_path`` (a
torchvision ``resnet18`` state dict) or from the torch hub cache
(``$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth``), keeps BatchNorm (replacing it would
ruin the weights) and normalises its [0, 1] input with the ImageNet mean and std.
An encoder built with ``init`` (the record :attr:`ResNet18Encoder.init` of an earlier load,
which exports carry) builds the same structure without reading any file: its weights come from
the state dict loaded next.

The tactile image on a ResNet-18
--------------------------------
A 20x5 input meets five stride-2 stages: conv1 (7x7, stride 2) 20x5 -> 10x3, max-pool
(stride 2) -> 5x2, layer1 -> 5x2, layer2 -> 3x1, layer3 -> 2x1, layer4 -> 1x1. So after the
stem a "pixel" spans four taxel columns, and the last stages run on 2x1 and 1x1 maps whose
3x3 convolutions see mostly zero padding. That is the paper's variant and the default here.
``upsample_to=(H, W)`` (e.g. (80, 20) or (64, 64)) first enlarges the image (nearest
neighbour, so each taxel stays a constant block) so the strides act on blocks rather than on
single taxels; it costs compute (80x20 is 16x the pixels), not parameters.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from forcediff.model.resnet import resnet18
from forcediff.model.small_conv import use_small_map_convs

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RESNET18_HUB_FILE = "resnet18-f37072fd.pth"
"""File name torchvision uses for ImageNet ResNet-18 weights in the hub cache."""
POOLS = ("avg", "spatial_softmax")
PRETRAINED_KINDS: tuple[str, ...] = ("none", "imagenet", "sim")
"""What an encoder starts from: random (GroupNorm), ImageNet (BatchNorm), the simulator (GroupNorm)."""


def pretrained_kind(value) -> str:
    """``False``/``None``/``"none"`` -> ``"none"``; ``True``/``"imagenet"`` -> ``"imagenet"``;
    ``"sim"`` -> ``"sim"``; anything else is a ValueError naming the accepted values."""
    if value is None or value is False or value == "none":
        return "none"
    if value is True or value == "imagenet":
        return "imagenet"
    if value == "sim":
        return "sim"
    raise ValueError(f"pretrained must be false, true, 'imagenet' or 'sim', got {value!r}")


def replace_batchnorm_with_groupnorm(module: nn.Module, group_size: int = 16) -> nn.Module:
    """Replace every BatchNorm2d of ``module`` (in place) by GroupNorm(channels // group_size)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(max(1, child.num_features // group_size), child.num_features))
        else:
            replace_batchnorm_with_groupnorm(child, group_size)
    return module


def find_pretrained_resnet18(path: str | os.PathLike | None) -> Path:
    """The ImageNet ResNet-18 state dict to load: ``path`` or the torch hub cache file."""
    if path:
        p = Path(path).expanduser()
        if not p.is_file():
            raise FileNotFoundError(f"pretrained_path {str(p)!r} does not exist (expected a torchvision "
                                    "resnet18 state dict saved with torch.save)")
        return p
    p = Path(torch.hub.get_dir()) / "checkpoints" / RESNET18_HUB_FILE
    if not p.is_file():
        raise FileNotFoundError(f"pretrained=True but no pretrained_path and no hub cache file {p}; "
                                "nothing can be downloaded at run time here: save torchvision's "
                                "resnet18 ImageNet state dict there or pass pretrained_path")
    return p


def load_imagenet(net: nn.Module, path) -> dict:
    """Load a torchvision ImageNet resnet18 state dict into ``net`` (BatchNorm); its record."""
    src = find_pretrained_resnet18(path)
    state = torch.load(src, map_location="cpu", weights_only=True)
    missing, unexpected = net.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    unexpected = [k for k in unexpected if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"pretrained_path {str(src)!r} is not a torchvision resnet18 state dict: "
                         f"missing {missing[:5]}, unexpected {unexpected[:5]}")
    from forcediff.model.pretrained import state_digest

    kept = {k: v for k, v in net.state_dict().items() if not k.startswith("fc.")}
    return {"kind": "imagenet", "path": str(src), "digest": state_digest(kept)}


def load_sim(net: nn.Module, path, name: str, geometry) -> dict:
    """Load a ``forcediff-pretrain`` trunk into ``net`` (GroupNorm, no ``fc``); its record."""
    from forcediff.model.pretrained import check_geometry, default_path, load_encoder

    src = Path(path) if path else default_path(name)
    state, info = load_encoder(src, name)
    if geometry is not None:
        check_geometry(info, src, name, geometry)
    missing, unexpected = net.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"{src}: not a ResNet-18 trunk with GroupNorm: missing {missing[:5]}, "
                         f"unexpected {list(unexpected)[:5]}")
    return {"kind": "sim", "path": str(src), "digest": info["digest"]}


class SpatialSoftmax(nn.Module):
    """Soft-argmax keypoints: (N, C, H, W) -> (N, 2 * K) expected (x, y) in [-1, 1] per keypoint."""

    def __init__(self, in_channels: int, height: int, width: int, num_keypoints: int):
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, kernel_size=1)
        xs, ys = np.meshgrid(np.linspace(-1.0, 1.0, width), np.linspace(-1.0, 1.0, height))
        grid = torch.from_numpy(np.stack([xs.ravel(), ys.ravel()], axis=1)).float()  # (H*W, 2)
        self.register_buffer("grid", grid, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.keypoints(x)
        attn = torch.softmax(k.flatten(2).float(), dim=-1)       # (N, K, H*W)
        return (attn @ self.grid).flatten(1)                      # (N, 2K)


class ResNet18Encoder(nn.Module):
    """ResNet-18 trunk -> feature vector.

    Args:
        input_size: (H, W) of the images the encoder will see (after cropping/upsampling);
            needed for the spatial-softmax grid.
        pool: ``"avg"`` (512-d) or ``"spatial_softmax"`` (2 * num_keypoints, Linear + ReLU).
        num_keypoints: keypoints of the spatial softmax.
        pretrained: ``False``, ``"imagenet"`` (or ``True``: keeps BatchNorm) or ``"sim"`` (see
            the module docstring).
        pretrained_path: the weights file (ImageNet: a torchvision resnet18 state dict, default
            the hub cache; sim: a ``forcediff-pretrain`` file, default ``data/encoders/<name>.safetensors``).
        input_range: ``"unit"`` for inputs in [0, 1] (camera) or ``"symmetric"`` for [-1, 1]
            (tactile); only matters for the ImageNet normalisation of a pretrained encoder.
        upsample_to: optional (H, W) nearest-neighbour upsampling applied first.
        channels_last: run the convolutions in channels-last memory format (faster on CPU/GPU).
        allow_autocast: False runs this encoder in fp32 even inside a bf16 autocast region (the
            tactile encoder: its 3x1 ... 1x1 maps gain nothing from bf16, and torch 2.14's
            oneDNN bf16 CPU path produced NaNs on them).
        name: ``"camera"`` or ``"tactile"``: which sim file and which error messages.
        geometry: the input geometry a sim file must have been trained at (e.g.
            ``{"camera_resize": [64, 64], "crop_size": [58, 58]}``); None: not checked.
        init: the :attr:`init` record of an earlier load: build without reading a file.

    :attr:`init` is None (random) or ``{"kind", "path", "digest"}`` of the loaded weights.

    Input (N, 3, H, W) float; output (N, feature_dim).
    """

    def __init__(self, input_size=(128, 128), pool: str = "avg", num_keypoints: int = 32,
                 pretrained: bool = False, pretrained_path: str | None = None,
                 input_range: str = "unit", upsample_to=None, channels_last: bool = True,
                 allow_autocast: bool = True, name: str = "camera", geometry=None, init=None):
        super().__init__()
        self.allow_autocast = bool(allow_autocast)
        if pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
        if input_range not in ("unit", "symmetric"):
            raise ValueError(f"input_range must be 'unit' or 'symmetric', got {input_range!r}")
        net = resnet18()
        kind = pretrained_kind(pretrained)
        self.pretrained = kind == "imagenet"   # BatchNorm and the ImageNet input statistics
        self.init = None if init is None else dict(init)
        if self.pretrained and init is None:
            self.init = load_imagenet(net, pretrained_path)
        if not self.pretrained:
            replace_batchnorm_with_groupnorm(net)
        if kind == "sim" and init is None:
            self.init = load_sim(net, pretrained_path, name, geometry)
        use_small_map_convs(net)   # layer4's tiny maps: one dense product at inference
        self.trunk = nn.Sequential(*list(net.children())[:-2])   # up to layer4, (N, 512, h, w)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.input_range = input_range
        self.upsample_to = tuple(int(v) for v in upsample_to) if upsample_to else None
        self.channels_last = bool(channels_last)
        self.pool_kind = pool
        if pool == "avg":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.feature_dim = 512
        else:
            h, w = self.upsample_to or tuple(input_size)
            with torch.no_grad():
                fh, fw = self.trunk(torch.zeros(2, 3, h, w)).shape[-2:]
            self.pool = nn.Sequential(SpatialSoftmax(512, fh, fw, num_keypoints),
                                      nn.Linear(2 * num_keypoints, 2 * num_keypoints), nn.ReLU())
            self.feature_dim = 2 * num_keypoints
        if self.channels_last:
            self.trunk.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, 3, H, W) float in [0, 1] ('unit') or [-1, 1] ('symmetric') -> (N, feature_dim)."""
        if not self.allow_autocast and torch.is_autocast_enabled(x.device.type):
            with torch.autocast(x.device.type, enabled=False):
                return self._forward(x.float())
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.upsample_to is not None:
            x = F.interpolate(x, size=self.upsample_to, mode="nearest")
        if self.pretrained:
            if self.input_range == "symmetric":
                x = (x + 1.0) * 0.5
            x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.pool(self.trunk(x)).float()


def crop_images(x: torch.Tensor, size: tuple[int, int], random: bool,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Crop (N, C, H, W) images to ``size``: centre crop, or an independent random crop per image."""
    n, _, h, w = x.shape
    ch, cw = size
    if (ch, cw) == (h, w):
        return x
    if ch > h or cw > w:
        raise ValueError(f"crop size {size} is larger than the image {(h, w)}")
    if not random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return x[:, :, top:top + ch, left:left + cw]
    dev = generator.device if generator is not None else x.device
    top = torch.randint(0, h - ch + 1, (n,), generator=generator, device=dev).to(x.device)
    left = torch.randint(0, w - cw + 1, (n,), generator=generator, device=dev).to(x.device)
    rows = (top[:, None] + torch.arange(ch, device=x.device))[:, None, :, None]   # (N, 1, ch, 1)
    cols = (left[:, None] + torch.arange(cw, device=x.device))[:, None, None, :]  # (N, 1, 1, cw)
    idx_n = torch.arange(n, device=x.device)[:, None, None, None]
    idx_c = torch.arange(x.shape[1], device=x.device)[None, :, None, None]
    return x[idx_n, idx_c, rows, cols]
