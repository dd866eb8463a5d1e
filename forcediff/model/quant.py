"""Symmetric int8 weight quantisation, per output channel: storage and the int8 inference kernel.

A float weight ``w`` becomes ``q = round(w / s)`` in [-127, 127] (int8) with one float32 scale
``s = max |w| / 127`` per output channel (an all-zero channel gets ``s = 1``), so
``dequantize(q, s) = q * s`` differs from ``w`` by at most ``s / 2`` per element. Quantising a
dequantised weight again gives back the same ``q`` (the channel's largest element is exactly
±127 s), so a policy loaded from int8 storage and re-quantised for int8 inference computes with
the stored integers.

:class:`Int8Matrix` is the weight of one matrix product (M outputs, K inputs) in the form the
CPU kernel ``torch._weight_int8pack_mm`` takes: int8 (M, K) with K padded by zero columns to a
multiple of :data:`K_MULTIPLE`, and bf16 scales (M,). Activations are rounded to bf16 for the
product (the kernel's fast path); the result comes back in the input's dtype.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

INT8_MAX = 127
"""Largest |q|: the symmetric range [-127, 127] (-128 is never used)."""
K_MULTIPLE = 16
"""``torch._weight_int8pack_mm`` needs its inner size padded to a multiple of this."""


def quantize_int8(w: torch.Tensor, reduce_dims: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric int8 quantisation of ``w`` with one scale per slice over ``reduce_dims``.

    Args:
        w: a float tensor (any shape).
        reduce_dims: the dims one scale covers (e.g. ``(1, 2)`` for a conv weight (out, in, k):
            one scale per output channel).
    Returns:
        ``q`` int8 of ``w``'s shape and ``scale`` float32 of ``w``'s shape with ``reduce_dims``
        of size 1 (broadcasts against ``q``).
    """
    w = w.detach().float()
    amax = w.abs().amax(dim=tuple(reduce_dims), keepdim=True)
    scale = torch.where(amax > 0, amax / INT8_MAX, torch.ones_like(amax))
    q = torch.round(w / scale).clamp_(-INT8_MAX, INT8_MAX).to(torch.int8)
    return q, scale


def dequantize_int8(q: torch.Tensor, scale: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``q * scale`` in ``dtype`` (computed in float32)."""
    return (q.float() * scale.float()).to(dtype)


def output_dims(module: nn.Module) -> tuple[int, ...]:
    """The dims of ``module.weight`` that index its outputs: dim 0 for Linear and Conv
    (out, in, ...), dims 1.. for a transposed conv (in, out, k...) — a transposed conv's
    output "channel" is one (out, tap) pair, one row of its matrix product."""
    if isinstance(module, nn.modules.conv._ConvNd) and module.transposed:
        return tuple(range(1, module.weight.ndim))
    return (0,)


def quantizable(module: nn.Module) -> bool:
    """Whether ``module``'s ``weight`` is quantised by int8 storage: Linear and Conv layers."""
    return isinstance(module, (nn.Linear, nn.modules.conv._ConvNd)) and module.weight is not None


def quantize_module_weight(module: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(q, scale) of ``module.weight``, one scale per output channel (:func:`output_dims`)."""
    w = module.weight
    keep = set(output_dims(module))
    return quantize_int8(w, [d for d in range(w.ndim) if d not in keep])


@dataclass(frozen=True)
class Int8Matrix:
    """An (M, K) weight for int8 matrix products: ``q`` int8 (M, K padded), ``scale`` (M,) bf16.

    Build with :meth:`quantize` (from a float matrix) or :meth:`from_quantized` (stored
    integers and float32 scales); multiply with :meth:`matmul`.
    """

    q: torch.Tensor
    scale: torch.Tensor
    k: int

    @classmethod
    def from_quantized(cls, q: torch.Tensor, scale: torch.Tensor) -> "Int8Matrix":
        """q: int8 (M, K); scale: (M,) or (M, 1) float per row."""
        k = q.shape[1]
        pad = -k % K_MULTIPLE
        q = F.pad(q, (0, pad)) if pad else q
        return cls(q.contiguous(), scale.reshape(-1).to(torch.bfloat16).contiguous(), k)

    @classmethod
    def quantize(cls, w: torch.Tensor) -> "Int8Matrix":
        """Per-row symmetric int8 of a float (M, K) matrix."""
        return cls.from_quantized(*quantize_int8(w, (1,)))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.q.shape[0], self.k)

    def dequantize(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """The (M, K) matrix the products use (bf16 scales), in ``dtype``."""
        return dequantize_int8(self.q[:, :self.k], self.scale[:, None], dtype)

    def matmul(self, x: torch.Tensor) -> torch.Tensor:
        """(N, K) @ (M, K)^T -> (N, M) in ``x``'s dtype (activations rounded to bf16)."""
        pad = self.q.shape[1] - self.k
        xb = x.to(torch.bfloat16)
        if pad:
            xb = F.pad(xb, (0, pad))
        return torch._weight_int8pack_mm(xb.contiguous(), self.q, self.scale).to(x.dtype)
