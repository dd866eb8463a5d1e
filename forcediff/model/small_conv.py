"""Convolutions on tiny feature maps computed as one dense matrix product.

The last stages of the ResNet-18s see maps of a few pixels: the camera's layer4 runs its
3x3 convolutions on 2x2 maps at the desk crop (58²), the tactile encoder's on 2x1 and 1x1 maps.
There most of a 3x3 kernel's taps fall on the zero padding, yet the generic convolution
kernels multiply them all. On a map this small the convolution is cheaper as the linear map it
is: ``y = x W_dense`` with ``x`` the flattened (H, W, C_in) input and ``W_dense`` the
(H W C_in, H_out W_out C_out) matrix whose entries are the kernel's taps (or 0 where a tap
falls on padding). For a 3x3 kernel on a 2x2 map that is 4/9 of the multiply-adds, in one
matrix product (faster per multiply-add than the convolution kernels on such shapes).

:class:`SmallMapConv2d` is an ``nn.Conv2d`` (same parameters and state_dict) that does this when
the map is small enough to gain (:func:`dense_is_cheaper`); everywhere else it is the plain
convolution. The dense matrix is built from the kernel by placing each tap where it lands, so
its entries are exactly the weights. Without autograd it is cached per input size and rebuilt
when the weight changes; with autograd (training) it is built at every call from the weight
itself, so the gradients flow to the kernel's taps through the placement (the tactile
encoder's training step on its 3x1 ... 1x1 maps is about 3.5x cheaper than with the generic
convolution kernels, the camera's about 15 %). In a bf16 autocast region, training takes the
plain path. Only the summation order differs from the plain path (float rounding).
"""

from __future__ import annotations

import torch
from torch import nn

DENSE_MAX_ENTRIES = 8 * 1024 * 1024
"""Largest dense matrix (entries, fp32: 32 MiB) a layer may cache per input size."""


def dense_is_cheaper(kernel_size: tuple[int, int], height: int, width: int) -> bool:
    """Whether the dense product needs at most half the convolution's multiply-adds.

    Dense: (H W C_in) x (H_out W_out C_out); direct: H_out W_out C_out x C_in kh kw. Their
    ratio is H W / (kh kw), whatever the channels and stride.
    """
    kh, kw = kernel_size
    return 2 * height * width <= kh * kw


class SmallMapConv2d(nn.Conv2d):
    """nn.Conv2d that computes small maps as one dense matrix product (see the module).

    Input (N, C_in, H, W) -> (N, C_out, H_out, W_out), in the input's memory format when that is
    channels-last (the dense path reads and writes (H, W, C) order, a view of channels-last).
    Groups 1, dilation 1 and zero padding only for the dense path; anything else runs plain.
    """

    dense_enabled = True
    """Class switch: False computes every call with the plain convolution (the reference path)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self._use_dense(x):
            return super().forward(x)
        n, _, h, w = x.shape
        if torch.is_grad_enabled():   # training: built from the weight, differentiable
            matrix, (ho, wo) = self._build_dense(self.weight, h, w, x.dtype, x.device)
        else:
            matrix, (ho, wo) = self._dense(h, w, x.dtype, x.device)
        flat = x.permute(0, 2, 3, 1).reshape(n, -1)                 # (N, H W C_in), (h, w, c) order
        y = flat @ matrix                                           # (N, H_out W_out C_out)
        if self.bias is not None:
            y = (y.view(n, ho * wo, -1) + self.bias.to(y.dtype)).view(n, -1)
        return y.view(n, ho, wo, -1).permute(0, 3, 1, 2)           # channels-last view

    def _use_dense(self, x: torch.Tensor) -> bool:
        if not self.dense_enabled or x.dim() != 4:
            return False
        if torch.is_grad_enabled() and torch.is_autocast_enabled(x.device.type):
            return False
        if torch.compiler.is_compiling():   # a compiled graph fuses the plain convolution itself
            return False
        if self.groups != 1 or self.dilation != (1, 1) or self.padding_mode != "zeros":
            return False
        if isinstance(self.padding, str) or x.dtype not in (torch.float32, torch.float64):
            return False
        h, w = x.shape[-2:]
        if not dense_is_cheaper(self.kernel_size, h, w):
            return False
        ho, wo = self._out_size(h, w)
        entries = h * w * self.in_channels * ho * wo * self.out_channels
        return ho > 0 and wo > 0 and entries <= DENSE_MAX_ENTRIES

    def _out_size(self, h: int, w: int) -> tuple[int, int]:
        (kh, kw), (sh, sw), (ph, pw) = self.kernel_size, self.stride, self.padding
        return (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1

    def _dense(self, h: int, w: int, dtype: torch.dtype, device: torch.device):
        """The cached (H W C_in, H_out W_out C_out) matrix for an (H, W) input."""
        version = (self.weight.data_ptr(), self.weight._version)   # changes with any weight update
        cache = self.__dict__.setdefault("_dense_cache", {})
        entry = cache.get((h, w, dtype, device))
        if entry is None or entry[0] != version:
            entry = cache[(h, w, dtype, device)] = (version, self._build_dense(self.weight.detach(), h, w,
                                                                              dtype, device))
        return entry[1]

    def _build_dense(self, weight: torch.Tensor, h: int, w: int, dtype: torch.dtype, device: torch.device):
        """Place every tap of ``weight`` (C_out, C_in, kh, kw): output pixel (a, b) reads input
        pixel (a s - p + i, b s - p + j) through ``weight[:, :, i, j]``; taps on the padding are
        left out (zeros). Differentiable in ``weight`` (stacked blocks, no in-place writes)."""
        (kh, kw), (sh, sw), (ph, pw) = self.kernel_size, self.stride, self.padding
        ho, wo = self._out_size(h, w)
        c_in, c_out = self.in_channels, self.out_channels
        taps = weight.to(device=device, dtype=dtype).permute(2, 3, 1, 0)   # kh, kw, C_in, C_out
        zero = taps.new_zeros(c_in, c_out)
        rows = []
        for y in range(h):
            for x in range(w):
                blocks = []
                for a in range(ho):
                    for b in range(wo):
                        i, j = y - a * sh + ph, x - b * sw + pw
                        blocks.append(taps[i, j] if 0 <= i < kh and 0 <= j < kw else zero)
                rows.append(torch.stack(blocks, 1))                     # C_in, H_out W_out, C_out
        matrix = torch.stack(rows, 0)                                   # H W, C_in, H_out W_out, C_out
        return matrix.reshape(h * w * c_in, ho * wo * c_out), (ho, wo)

    def release_dense_cache(self) -> None:
        """Free the cached dense matrices (rebuilt on the next small-map inference call)."""
        self.__dict__.pop("_dense_cache", None)


def use_small_map_convs(module: nn.Module) -> nn.Module:
    """Make every plain ``nn.Conv2d`` in ``module`` a :class:`SmallMapConv2d`, in place.

    The layers keep their parameters, buffers and state_dict keys; nothing is re-initialised,
    so the random-number stream (and a seeded model's weights) is the same as without the
    swap. Returns ``module``.
    """
    for m in module.modules():
        if type(m) is nn.Conv2d:
            m.__class__ = SmallMapConv2d
    return module
