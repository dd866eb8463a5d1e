"""Mish with a cheaper inference path for large fp32 tensors.

mish(x) = x tanh(softplus(x)). With e = exp(x), tanh(log(1 + e)) = ((1 + e)² − 1) / ((1 + e)² +
1) = n / (n + 2), n = e (e + 2): the same function from one exp and four cheap element-wise ops.
On the 2-core AVX2 CPU of ``docs/benchmarks.md`` torch's mish kernel costs ≈ 8 ns per element on
the U-Net's (16, 512, 4) activations against ≈ 2.5 ns for this form (3×; torch's kernel is about
9 % of a batch-16 chunk's inference). The exp's argument is clamped at 20 (n / (n + 2) is
exactly 1 in fp32 well before that, and e² would overflow past 44); x = ±inf give what torch
gives (inf, NaN).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

FAST_MISH_MIN_NUMEL = 8192
"""Below this many elements the four extra kernel launches cost more than they save (batch 1)."""
_EXP_CLAMP = 20.0


def mish_by_exp(x: torch.Tensor) -> torch.Tensor:
    """x n / (n + 2), n = e (e + 2), e = exp(min(x, 20)): mish to float rounding (≤ 1 ulp-ish
    of fp32: 1e-6 at |x| ≈ 10, tested against ``torch.nn.functional.mish``)."""
    e = x.clamp(max=_EXP_CLAMP).exp_()
    n = e.add(2.0).mul_(e)
    return n.div_(n + 2.0).mul_(x)


class Mish(nn.Mish):
    """``nn.Mish`` (no parameters; the same state dict) that, when gradients are off, computes
    fp32 tensors of at least :data:`FAST_MISH_MIN_NUMEL` elements with :func:`mish_by_exp`.
    Training (gradients on) always uses torch's kernel and its fused backward. Class switch
    :attr:`fast_enabled` (False: torch's kernel everywhere, the reference path)."""

    fast_enabled = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.fast_enabled and x.dtype == torch.float32 and x.numel() >= FAST_MISH_MIN_NUMEL
                and not torch.is_grad_enabled()):
            return mish_by_exp(x)
        return F.mish(x, inplace=self.inplace)
