"""Normaliser for policy inputs and outputs, stored as tensors in the policy's state_dict.

One :class:`Normalizer` maps every key the policy sees to the network's range:

==============  =============================  ======================================
key             input (what ``normalize`` gets)  mapping
==============  =============================  ======================================
``tcp_pose``    (..., 7) m + quat xyzw         quaternion canonicalised, then fitted
                                               'limits' affine to [-1, 1] per component
``wrench``      (..., 6) N, N·m                fitted 'limits' to [-1, 1]
``action``      (..., 8) pose + g              quaternion canonicalised, fitted 'limits'
``pressure``    (..., 1) *binary* grasp 0/1    fixed 2 p - 1 -> {-1, 1} (not fitted: the
                                               policy derives it from kPa with
                                               :func:`forcediff.schema.binary_pressure`)
``camera``      (..., 128, 128, 3) uint8       x / 255 -> [0, 1] (ImageNet statistics are
                                               the encoder's job, only when pretrained)
``tactile``     (..., 20, 5, 3) uint8 image    x / 127.5 - 1 -> [-1, 1] (the policy's
                                               ``normalize_obs`` encodes raw forces with
                                               :func:`forcediff.tactile.tactile_image_torch`)
==============  =============================  ======================================

'limits' follows Diffusion Policy's normaliser: ``y = scale * x + offset`` with
``scale = 2 / (max - min)``; a component whose range is below ``range_eps`` (qx, qy under
level roll and pitch, the expert's fixed height z, a gripper that never closes) gets
``scale = 1`` and an offset that maps its constant value to 0, so nothing divides by zero.
:meth:`Normalizer.unnormalize` returns such a *constant component* as its fitted constant,
whatever the network produced: with ``scale = 1`` the sampler's residual error would come back
in raw units (metres for z), and the demonstrations carry nothing that could vary it.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torch import nn

from forcediff.schema import ACTION_KEY, ACTION_QUAT, ALL_FIELDS, POSE_QUAT, canonicalize_quat

FITTED_KEYS: tuple[str, ...] = ("tcp_pose", "wrench", ACTION_KEY)
"""Keys whose affine map is fitted ('limits') from data."""
QUAT_SLICES: dict[str, slice] = {"tcp_pose": POSE_QUAT, ACTION_KEY: ACTION_QUAT}
"""Where each fitted key holds an x, y, z, w quaternion (canonicalised before fit and use)."""
FIXED_KEYS: tuple[str, ...] = ("pressure", "camera", "tactile")
"""Keys with a fixed (data-independent) map."""
RANGE_EPS: float = 1e-4
"""Components whose fitted range is below this are treated as constant."""


def canonicalize_key(key: str, x):
    """Canonicalise the quaternion part of ``tcp_pose``/``action`` (numpy or torch), else pass."""
    sl = QUAT_SLICES.get(key)
    if sl is None:
        return x
    if isinstance(x, torch.Tensor):
        x = x.clone()
    else:
        x = np.array(x, copy=True)
    x[..., sl] = canonicalize_quat(x[..., sl])
    return x


def _as_numpy(source, key: str) -> np.ndarray:
    """Fetch all steps of ``key`` from a mapping or a ReplayBuffer (``buffer[key]``)."""
    try:
        a = source[key]
    except KeyError as e:
        raise KeyError(f"Normalizer.fit: source has no key '{key}'") from e
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a)


class Normalizer(nn.Module):
    """Per-key affine normaliser whose parameters are registered buffers.

    Build it unfitted (identity on fitted keys) so ``load_state_dict`` can fill it from a
    checkpoint, or fitted with :meth:`fit`. ``normalize``/``unnormalize`` take torch tensors
    of shape (..., *field_shape) on any device and return float32 on that device.

    Args:
        range_eps: see :data:`RANGE_EPS`.
    """

    def __init__(self, range_eps: float = RANGE_EPS):
        super().__init__()
        self.range_eps = float(range_eps)
        for key in FITTED_KEYS:
            dim = ALL_FIELDS[key].shape[0]
            self.register_buffer(f"{key}_scale", torch.ones(dim))
            self.register_buffer(f"{key}_offset", torch.zeros(dim))
            self.register_buffer(f"{key}_min", torch.zeros(dim))
            self.register_buffer(f"{key}_max", torch.zeros(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # ---------------------------------------------------------------- fitting
    @torch.no_grad()
    def fit(self, source) -> "Normalizer":
        """Fit the 'limits' maps of :data:`FITTED_KEYS`.

        Args:
            source: a :class:`~forcediff.data.replay_buffer.ReplayBuffer` (its committed
                steps) or a mapping key -> array of shape (N, *field_shape) (numpy or torch);
                any leading axes are flattened.
        Returns:
            self.
        """
        for key in FITTED_KEYS:
            dim = ALL_FIELDS[key].shape[0]
            a = _as_numpy(source, key).astype(np.float64)
            if a.shape[-1] != dim or a.size == 0:
                raise ValueError(f"Normalizer.fit: key '{key}' has shape {a.shape}, "
                                 f"expected (N>0, ..., {dim})")
            a = canonicalize_key(key, a.reshape(-1, dim))
            if not np.all(np.isfinite(a)):
                raise ValueError(f"Normalizer.fit: key '{key}' contains NaN or inf")
            lo, hi = a.min(axis=0), a.max(axis=0)
            rng = hi - lo
            const = rng < self.range_eps
            scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng))
            offset = np.where(const, -(hi + lo) / 2.0, -1.0 - scale * lo)
            getattr(self, f"{key}_scale").copy_(torch.as_tensor(scale))
            getattr(self, f"{key}_offset").copy_(torch.as_tensor(offset))
            getattr(self, f"{key}_min").copy_(torch.as_tensor(lo))
            getattr(self, f"{key}_max").copy_(torch.as_tensor(hi))
        self.fitted.fill_(True)
        return self

    # ---------------------------------------------------------------- mapping
    def _affine(self, key: str):
        return getattr(self, f"{key}_scale"), getattr(self, f"{key}_offset")

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Raw schema values of ``key`` -> network range (float32, same device)."""
        x = torch.as_tensor(x)
        if key in FITTED_KEYS:
            if not bool(self.fitted):
                raise RuntimeError("Normalizer is not fitted: call fit(buffer) or load_state_dict")
            scale, offset = self._affine(key)
            x = canonicalize_key(key, x.to(scale.device, torch.float32))
            return x * scale.float() + offset.float()
        if key == "pressure":
            return x.float() * 2.0 - 1.0
        if key == "camera":
            return x.float() / 255.0
        if key == "tactile":
            if tuple(x.shape[-3:]) == ALL_FIELDS["tactile"].shape:
                raise ValueError("Normalizer.normalize('tactile'): got raw taxel forces (..., 2, 49, 3); "
                                 "it maps the tactile image (forcediff.tactile.tactile_image_torch, as "
                                 "DiffusionPolicy.normalize_obs does)")
            return x.float() / 127.5 - 1.0
        raise KeyError(f"Normalizer has no map for key '{key}'; known: "
                       f"{list(FITTED_KEYS) + list(FIXED_KEYS)}")

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize` (float32). ``action`` comes back with canonical
        quaternions (not re-normalised to unit length); ``tactile`` as image values 0..255."""
        y = torch.as_tensor(y)
        if key in FITTED_KEYS:
            if not bool(self.fitted):
                raise RuntimeError("Normalizer is not fitted: call fit(buffer) or load_state_dict")
            scale, offset = self._affine(key)
            x = (y.to(scale.device, torch.float32) - offset.float()) / scale.float()
            const, value = self.constant_components(key)
            return torch.where(const, value, x)
        if key == "pressure":
            return (y.float() + 1.0) / 2.0
        if key == "camera":
            return y.float() * 255.0
        if key == "tactile":
            return (y.float() + 1.0) * 127.5
        raise KeyError(f"Normalizer has no map for key '{key}'; known: "
                       f"{list(FITTED_KEYS) + list(FIXED_KEYS)}")

    def constant_components(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(mask, value) of ``key``'s components whose fitted range is below ``range_eps``: a
        bool (D,) mask and their fitted constant (D,) float32 (the midpoint of min and max)."""
        lo = getattr(self, f"{key}_min").float()
        hi = getattr(self, f"{key}_max").float()
        return (hi - lo) < self.range_eps, (hi + lo) / 2.0

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Normalise every known key of a dict (unknown keys pass through unchanged)."""
        known = set(FITTED_KEYS) | set(FIXED_KEYS)
        return {k: (self.normalize(k, v) if k in known else v) for k, v in batch.items()}

    def stats(self) -> dict[str, dict[str, list[float]]]:
        """Fitted min/max per key (plain lists, for logs and reports)."""
        return {k: {"min": getattr(self, f"{k}_min").tolist(),
                    "max": getattr(self, f"{k}_max").tolist()} for k in FITTED_KEYS}
