"""Frozen encoders: fixed crops, and features computed once instead of at every step.

With ``policy.freeze_camera`` (``freeze_tactile``) the encoder's weights do not train
(``requires_grad`` off, kept in eval mode), so its output depends only on the frame and the
crop. The camera crop is then one of ``frozen_crops`` = K fixed crops (:func:`fixed_crop_offsets`:
crop 0 is the centre crop evaluation uses, the others drawn once from a fixed seed); in
training each frame of a batch takes one of the K at random (:func:`draw_crop_index`), in
evaluation crop 0. A frame's K features can therefore be computed once per buffer
(:mod:`forcediff.model.feature_cache`) and looked up: the training batch then carries
``camera_feature`` (B, T, K, D) and/or ``tactile_feature`` (B, T, D) instead of the images,
and the step runs only the rest of the network. Both paths give the same loss (same RNG draws).
"""

from __future__ import annotations

import numpy as np
import torch

CAMERA_FEATURE = "camera_feature"
"""Batch key of cached camera features, (B, T, K, D) float32."""
TACTILE_FEATURE = "tactile_feature"
"""Batch key of cached tactile features, (B, T, D) float32."""
FEATURE_KEYS: dict[str, str] = {"camera": CAMERA_FEATURE, "tactile": TACTILE_FEATURE}
"""Raw observation key -> the batch key of its cached features."""
FROZEN_CROP_SEED = 20_251_224
"""Seed of the fixed crops 1 .. K-1 (crop 0 is the centre)."""


def fixed_crop_offsets(image_hw, crop_hw, k: int) -> torch.Tensor:
    """(K, 2) int64 (top, left) of the K fixed crops of ``crop_hw`` in an ``image_hw`` image:
    row 0 the centre crop (as :func:`forcediff.model.vision.crop_images` with random=False),
    rows 1.. uniform over the valid offsets from :data:`FROZEN_CROP_SEED`."""
    (h, w), (ch, cw) = tuple(int(v) for v in image_hw), tuple(int(v) for v in crop_hw)
    if int(k) < 1:
        raise ValueError(f"policy.frozen_crops must be >= 1, got {k}")
    rng = np.random.default_rng(FROZEN_CROP_SEED)
    rows = [((h - ch) // 2, (w - cw) // 2)]
    rows += [(int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))) for _ in range(int(k) - 1)]
    return torch.tensor(rows, dtype=torch.int64)


def crop_at(x: torch.Tensor, offsets: torch.Tensor, size) -> torch.Tensor:
    """Crop each image of (N, C, H, W) ``x`` at its own (top, left) of ``offsets`` (N, 2)."""
    ch, cw = (int(v) for v in size)
    n = x.shape[0]
    top, left = offsets[:, 0].to(x.device), offsets[:, 1].to(x.device)
    rows = (top[:, None] + torch.arange(ch, device=x.device))[:, None, :, None]
    cols = (left[:, None] + torch.arange(cw, device=x.device))[:, None, None, :]
    idx_n = torch.arange(n, device=x.device)[:, None, None, None]
    idx_c = torch.arange(x.shape[1], device=x.device)[None, :, None, None]
    return x[idx_n, idx_c, rows, cols]


def draw_crop_index(n: int, k: int, training: bool) -> torch.Tensor:
    """(n,) int64 crop indices: uniform over K from the global CPU generator in training (no
    draw when K = 1), zeros (the centre crop) in evaluation."""
    if not training or int(k) == 1:
        return torch.zeros(int(n), dtype=torch.int64)
    return torch.randint(0, int(k), (int(n),))


def freeze(module: torch.nn.Module) -> torch.nn.Module:
    """Turn off ``requires_grad`` on every parameter of ``module`` and put it in eval mode."""
    for p in module.parameters():
        p.requires_grad_(False)
    return module.eval()


def split_cached(batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """(the batch with a zero-stride placeholder for each image key its cached features replace,
    the cached features). The placeholders pass the schema check; the encoder never reads them."""
    from forcediff.schema import OBS_FIELDS

    cached = {v: batch[v] for v in FEATURE_KEYS.values() if v in batch}
    if not cached:
        return batch, {}
    out = {k: v for k, v in batch.items() if k not in cached}
    b, t = batch["tcp_pose"].shape[:2]
    for raw, key in FEATURE_KEYS.items():
        if key in cached and raw not in out:
            field = OBS_FIELDS[raw]
            dtype = torch.from_numpy(np.zeros(0, field.dtype)).dtype
            out[raw] = torch.zeros((1, 1, *field.shape), dtype=dtype).expand(b, t, *field.shape)
    return out, cached
