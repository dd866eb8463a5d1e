"""ConditionalUnet1D: the temporal U-Net of Diffusion Policy (Chi et al., 2023), FiLM-conditioned.

The network maps a noisy action sequence ``x`` (B, T, action_dim), a diffusion step ``t`` (B,)
and a global condition ``cond`` (B, cond_dim) — the observation features of the n_obs_steps
frames — to a prediction (B, T, action_dim) of the noise (epsilon) or of the clean sample.

Structure (kernel 5, GroupNorm with 8 groups, Mish, sinusoidal step embedding of 128):

    step embedding: sinusoid(128) -> Linear(128, 512) -> Mish -> Linear(512, 128)
    FiLM condition  c = [step embedding, global cond]
    down levels d_i in down_dims: ResBlock(d_{i-1} -> d_i), ResBlock(d_i -> d_i), stride-2 Conv
                                  (no downsampling after the last level)
    middle:                       2 x ResBlock(d_last -> d_last)
    up levels (reversed, skip):   ResBlock(2 d_i -> d_{i-1}), ResBlock(d_{i-1}), ConvTranspose x2
    final:                        Conv(d_0) -> GN -> Mish -> 1x1 Conv(d_0 -> action_dim)

Each ResBlock is ``Conv-GN-Mish``, FiLM ``scale * h + bias`` from ``Linear(Mish(c))``, then
``Conv-GN-Mish`` plus a (1x1 conv) residual. With down_dims [512, 1024, 2048] this is the
paper-scale network (≈ 250 M parameters, depending on cond_dim); T must be divisible by
2 ** (len(down_dims) - 1).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from forcediff.model.activations import Mish
from forcediff.model.quant import Int8Matrix


class _InferenceWeightCache:
    """Mixin: a persistent low-precision copy of ``weight`` as a (out, in * k) matrix for inference.

    ``inference_dtype`` (set through :meth:`ConditionalUnet1D.set_inference_dtype`) selects the
    dtype of that copy: ``torch.bfloat16``, or ``torch.int8`` for an :class:`Int8Matrix`
    (per-output-row symmetric int8 with bf16 scales); the copy is rebuilt whenever the weight
    changes (the parameter's version counter, data pointer or device), so optimiser or EMA
    updates are always seen. It is used only when autograd is off, so training always
    differentiates through the fp32 parameter.
    """

    inference_dtype: torch.dtype | None = None

    def _as_matrix(self, w: torch.Tensor) -> torch.Tensor:
        """The weight as the (out, in * k) matrix of the product (a view where possible)."""
        return w.reshape(w.shape[0], -1)

    def _build(self, w: torch.Tensor) -> torch.Tensor | Int8Matrix:
        """The inference copy of the (detached) weight ``w`` in ``inference_dtype``."""
        if self.inference_dtype == torch.int8:
            return Int8Matrix.quantize(self._as_matrix(w))
        return self._as_matrix(w).to(self.inference_dtype).contiguous()

    def _key(self) -> tuple:
        w = self.weight
        return (w._version, w.data_ptr(), w.device)

    def seed_int8(self, q: torch.Tensor, scale: torch.Tensor) -> None:
        """Use stored int8 weights as the int8 copy of the current weight (no re-quantisation).

        ``q`` int8 and ``scale`` float32 are shaped like ``weight``, one scale per output
        channel (:func:`forcediff.model.quant.quantize_module_weight`); ``weight`` must hold
        their dequantised values (as loading an int8 export leaves it).
        """
        if q.shape != self.weight.shape or q.dtype != torch.int8:
            raise ValueError(f"int8 weights {tuple(q.shape)} {q.dtype} do not fit weight "
                             f"{tuple(self.weight.shape)}")
        dev = self.weight.device
        matrix = Int8Matrix.from_quantized(self._as_matrix(q.to(dev)), self._as_matrix(scale.to(dev)))
        self.__dict__.setdefault("_caches", {})[torch.int8] = (self._key(), matrix)

    def _weight_matrix(self) -> torch.Tensor:
        w = self.weight
        dtype = self.inference_dtype
        if dtype is None or (torch.is_grad_enabled() and w.requires_grad):
            return self._as_matrix(w)
        caches = self.__dict__.setdefault("_caches", {})     # dtype -> (key, matrix); not in state_dict
        entry = caches.get(dtype)
        if torch.compiler.is_compiling():
            # inside a compiled graph: the copy validated eagerly by refresh_inference_cache()
            # (data-pointer checks cannot be traced); without one, cast inside the graph
            return entry[1] if entry is not None else self._build(w.detach())
        key = self._key()
        if entry is None or entry[0] != key:
            entry = caches[dtype] = (key, self._build(w.detach()))
        return entry[1]

    @property
    def _cache(self) -> torch.Tensor | Int8Matrix | None:
        """The cached matrix of the current ``inference_dtype`` (None before first use)."""
        entry = self.__dict__.get("_caches", {}).get(self.inference_dtype)
        return None if entry is None else entry[1]

    def release_inference_cache(self) -> None:
        """Free every low-precision weight copy (rebuilt on the next inference call)."""
        self.__dict__.pop("_caches", None)

    def _matmul(self, x2d: torch.Tensor, w2d: torch.Tensor | Int8Matrix) -> torch.Tensor:
        """(N, K) @ (M, K)^T in the weight's dtype, returned in the input's dtype (bias not added)."""
        if isinstance(w2d, Int8Matrix):
            return w2d.matmul(x2d)
        return F.linear(x2d.to(w2d.dtype), w2d).to(x2d.dtype)


class MatmulConv1d(_InferenceWeightCache, nn.Conv1d):
    """nn.Conv1d (same parameters and state_dict) computed as im2col + one matrix product.

    For the short sequences of action diffusion (T = 4 ... 16) and wide channels this is several
    times faster on CPU than the generic convolution kernels, in fp32 and bf16 alike, and the
    same maths (a sum over input channels and taps). Supports any kernel, stride and zero
    padding; dilation 1 and groups 1 only.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.dilation != (1,) or self.groups != 1 or self.padding_mode != "zeros":
            raise ValueError("MatmulConv1d supports dilation 1, groups 1 and zero padding only")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C_in, T) -> (B, C_out, T_out)."""
        (k,), (s,), (p,) = self.kernel_size, self.stride, self.padding
        b = x.shape[0]
        if p:
            x = F.pad(x, (p, p))
        cols = x.unfold(2, k, s)                      # (B, C_in, T_out, k)
        t_out = cols.shape[2]
        cols = cols.permute(0, 2, 1, 3).reshape(b * t_out, -1)   # (B*T_out, C_in*k), k fastest
        y = self._matmul(cols, self._weight_matrix())
        if self.bias is not None:
            y = y + self.bias.to(y.dtype)
        return y.reshape(b, t_out, -1).transpose(1, 2)


class MatmulConvTranspose1d(_InferenceWeightCache, nn.ConvTranspose1d):
    """nn.ConvTranspose1d computed as one matrix product followed by col2im (``F.fold``)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.dilation != (1,) or self.groups != 1 or self.output_padding != (0,):
            raise ValueError("MatmulConvTranspose1d supports dilation 1, groups 1, output_padding 0")

    def _as_matrix(self, w: torch.Tensor) -> torch.Tensor:
        # weight (C_in, C_out, k) -> matrix (C_out * k, C_in)
        return w.flatten(1).t()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C_in, T) -> (B, C_out, (T - 1) * stride - 2 * padding + k)."""
        (k,), (s,), (p,) = self.kernel_size, self.stride, self.padding
        b, _, t = x.shape
        z = self._matmul(x.transpose(1, 2).reshape(b * t, -1), self._weight_matrix())  # (B*T, C_out*k)
        z = z.reshape(b, t, -1).transpose(1, 2)                                       # (B, C_out*k, T)
        full = (t - 1) * s + k
        y = F.fold(z, output_size=(1, full), kernel_size=(1, k),
                   stride=(1, s))[:, :, 0, p:full - p]
        if self.bias is not None:
            y = y + self.bias.to(y.dtype)[:, None]
        return y


class MatmulLinear(_InferenceWeightCache, nn.Linear):
    """nn.Linear that uses the persistent low-precision weight copy at inference."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self._matmul(x.reshape(-1, x.shape[-1]), self._weight_matrix()).reshape(*x.shape[:-1], -1)
        return y + self.bias.to(y.dtype) if self.bias is not None else y


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sinusoidal embedding of the diffusion step: (B,) -> (B, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"step embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.to(self.freqs.dtype)[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish on (B, C, T) (:class:`~forcediff.model.activations.Mish`:
    ``nn.Mish`` with a cheaper inference path for batched fp32 activations)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(MatmulConv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, c_out), Mish())


class FiLMResBlock1D(nn.Module):
    """Residual block whose hidden features are modulated by ``scale * h + bias`` from the condition."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.c_out = c_out
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), MatmulLinear(cond_dim, 2 * c_out))
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.residual = MatmulConv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None,
                film: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, c_in, T); cond: (B, cond_dim) or precomputed film (B, 2 c_out) -> (B, c_out, T)."""
        h = self.block1(x)
        if film is None:
            film = self.film(cond)
        scale, bias = film.to(h.dtype).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Temporal U-Net over action sequences with FiLM global conditioning.

    Args:
        action_dim: channels of the denoised sequence (8 for forcediff actions).
        global_cond_dim: size of the observation condition (B, global_cond_dim).
        down_dims: channel widths of the levels; the paper scale is [512, 1024, 2048].
        kernel_size: temporal kernel (5).
        n_groups: GroupNorm groups (8).
        step_embed_dim: diffusion step embedding size (128).
    """

    split_film = True
    """Class switch of :meth:`film_params`: split each FiLM product into its step and observation
    parts (False: one product over every step and batch row, the reference path)."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims=(512, 1024, 2048),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int = 128):
        super().__init__()
        down_dims = [int(d) for d in down_dims]
        if not down_dims:
            raise ValueError("down_dims must name at least one level")
        bad = [d for d in down_dims if d % n_groups]
        if bad:
            raise ValueError(f"down_dims {down_dims}: widths {bad} are not divisible by n_groups={n_groups}")
        self.action_dim = action_dim
        self.down_dims = down_dims
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim

        def block(c_in, c_out):
            return FiLMResBlock1D(c_in, c_out, cond_dim, kernel_size, n_groups)

        widths = [action_dim] + down_dims
        self.down = nn.ModuleList()
        for i in range(len(down_dims)):
            c = widths[i + 1]
            last = i == len(down_dims) - 1
            self.down.append(nn.ModuleList([
                block(widths[i], c), block(c, c),
                nn.Identity() if last else MatmulConv1d(c, c, 3, stride=2, padding=1)]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for i in reversed(range(1, len(down_dims))):
            self.up.append(nn.ModuleList([
                block(2 * down_dims[i], down_dims[i - 1]), block(down_dims[i - 1], down_dims[i - 1]),
                MatmulConvTranspose1d(down_dims[i - 1], down_dims[i - 1], 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   MatmulConv1d(down_dims[0], action_dim, 1))

    def set_inference_dtype(self, dtype: torch.dtype | None) -> None:
        """Use a persistent ``dtype`` copy of the conv/linear weights when autograd is off.

        ``torch.bfloat16`` halves the bytes streamed per denoising step (the batch-1 bottleneck),
        ``torch.int8`` quarters them (per-output-row symmetric int8 weights, bf16 scales, the
        activations rounded to bf16 for each product: :class:`~forcediff.model.quant.Int8Matrix`);
        ``None`` (default) computes with the fp32 parameters. Activations, GroupNorm and the
        residual sums stay in the input's dtype; only the matrix products run in ``dtype``.
        Copies are kept per dtype, so switching back and forth does not rebuild them (each is
        rebuilt only when its weight changes); :meth:`release_inference_cache` frees them.
        """
        for m in self.modules():
            if isinstance(m, _InferenceWeightCache):
                m.inference_dtype = dtype

    def refresh_inference_cache(self) -> None:
        """Build or re-validate every low-precision weight copy now (eagerly).

        Called before each denoising loop of a compiled policy, so that the compiled U-Net
        (which cannot check the weights' version counters inside its graph) always reads copies
        of the current weights.
        """
        if torch.is_grad_enabled():
            return
        for m in self.modules():
            if isinstance(m, _InferenceWeightCache) and m.inference_dtype is not None:
                m._weight_matrix()

    def release_inference_cache(self) -> None:
        """Free the persistent low-precision weight copies (e.g. after switching back to fp32)."""
        for m in self.modules():
            if isinstance(m, _InferenceWeightCache):
                m.release_inference_cache()

    @property
    def temporal_multiple(self) -> int:
        """The sequence length T must be a multiple of this."""
        return 2 ** (len(self.down_dims) - 1)

    def _blocks(self) -> list[FiLMResBlock1D]:
        """The FiLM blocks in the order forward() visits them."""
        out = []
        for res1, res2, _ in self.down:
            out += [res1, res2]
        out += list(self.mid)
        for res1, res2, _ in self.up:
            out += [res1, res2]
        return out

    def condition(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """FiLM condition c = [step embedding(t), global_cond]: (B,), (B, D) -> (B, 128 + D)."""
        return torch.cat([self.step_encoder(timestep).to(global_cond.dtype), global_cond], dim=-1)

    def film_params(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """Every block's FiLM (scale, bias) for all denoising steps at once.

        The FiLM layers see only (t, global_cond), which are known before sampling starts. Each
        block's ``Linear(Mish(c))`` with ``c = [e(t), g]`` splits exactly into a step part and an
        observation part, ``W_e Mish(e(t)) + W_g Mish(g) + b`` (Mish acts element by element), so
        the wide observation part is computed once per batch row instead of once per row and
        step: S x fewer multiply-adds for the same numbers up to float rounding (the two partial
        sums are added in another order). Blocks whose weight copy is int8 (an
        ``inference_dtype`` that stores no plain matrix to split), and every block when the class
        switch :attr:`split_film` is False (the reference path), compute ``Linear(Mish(c))`` over
        all S x B rows as one product.

        Args:
            timesteps: (S,) the sampler's steps; global_cond: (B, D).
        Returns:
            one (S, B, 2 C_block) tensor per block, in forward order.
        """
        s, b = timesteps.shape[0], global_cond.shape[0]
        step = self.step_encoder(timesteps).to(global_cond.dtype)          # (S, E)
        n_step = step.shape[1]
        m_step, m_obs = F.mish(step), F.mish(global_cond)
        joint = None
        out = []
        for blk in self._blocks():
            lin = blk.film[1]                    # film = Sequential(Mish, MatmulLinear)
            w = lin._weight_matrix()
            if not (self.split_film and isinstance(w, torch.Tensor)):
                if joint is None:   # (S*B, cond_dim), row k*B + j: step k, batch row j
                    joint = self.condition(timesteps.repeat_interleave(b), global_cond.repeat(s, 1))
                out.append(blk.film(joint).reshape(s, b, -1))
                continue
            f_step = lin._matmul(m_step, w[:, :n_step])                      # (S, 2C)
            f_obs = lin._matmul(m_obs, w[:, n_step:])                        # (B, 2C)
            if lin.bias is not None:
                f_obs = f_obs + lin.bias.to(f_obs.dtype)
            out.append(f_step[:, None, :] + f_obs[None, :, :])
        return out

    def forward(self, x: torch.Tensor, timestep: torch.Tensor | None, global_cond: torch.Tensor | None,
                film: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Predict noise/sample for a noisy sequence.

        Args:
            x: (B, T, action_dim) noisy actions.
            timestep: (B,) or scalar long diffusion step (ignored when ``film`` is given).
            global_cond: (B, global_cond_dim) observation features (ignored with ``film``).
            film: optional per-block FiLM parameters for this step, each (B, 2 C) (from
                :meth:`film_params` indexed at one step).
        Returns:
            (B, T, action_dim).
        """
        if x.shape[1] % self.temporal_multiple:
            raise ValueError(f"sequence length {x.shape[1]} is not a multiple of {self.temporal_multiple}")
        if film is None:
            if timestep.ndim == 0:
                timestep = timestep.expand(x.shape[0])
            cond = self.condition(timestep, global_cond)
            films = [None] * len(self._blocks())
        else:
            cond, films = None, list(film)
        films.reverse()
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            h = res1(h, cond, films.pop())
            h = res2(h, cond, films.pop())
            skips.append(h)
            h = downsample(h)
        for res in self.mid:
            h = res(h, cond, films.pop())
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res1(h, cond, films.pop())
            h = upsample(res2(h, cond, films.pop()))
        return self.final(h).transpose(1, 2)


def seed_int8_weights(root: nn.Module, stored: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Seed the int8 inference copies of ``root``'s layers from stored int8 weights.

    Args:
        root: a module (e.g. a policy) whose layers run ``inference_dtype=torch.int8``.
        stored: ``"<layer name>.weight" -> (q, scale)`` as an int8 export holds them, the names
            relative to ``root``; ``root``'s weights must hold their dequantised values.
    Returns:
        how many layers were seeded (layers not running int8 inference are left alone).
    """
    n = 0
    for name, m in root.named_modules():
        key = f"{name}.weight" if name else "weight"
        if isinstance(m, _InferenceWeightCache) and m.inference_dtype == torch.int8 and key in stored:
            m.seed_int8(*stored[key])
            n += 1
    return n
