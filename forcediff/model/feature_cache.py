"""The frozen encoders' features of every frame of a buffer, computed once and kept beside it.

A frozen encoder (``policy.freeze_camera`` / ``freeze_tactile``, :mod:`forcediff.model.frozen`)
gives each frame the same feature at every step, so training computes them once per buffer:

    <buffer>.features/camera.npz     features (n_steps, K, 512) float32, one row per buffer step
    <buffer>.features/tactile.npz    features (n_steps, 512) float32

Each file stores its **key** (JSON): the encoder's weight digest
(:func:`forcediff.model.pretrained.state_digest` of its state dict), the input geometry (resize,
crop size, the K crop offsets; the tactile upsampling), the buffer's step count and a digest of
its ``episode_ends``, and the ``episode_ends`` themselves. A file whose encoder or geometry differs
from the policy's is recomputed and replaced (written to a temporary file, then renamed). A
buffer that has grown by appended episodes (its earlier ``episode_ends`` unchanged, as DAgger's
rounds and a collection's top-up leave them) keeps the cached rows and only the new episodes'
frames are encoded.

:func:`cached_inputs` returns the per-step arrays for the dataset's ``extra`` (batch keys
``camera_feature``, ``tactile_feature``) and the raw keys the dataset then need not load.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from forcediff.atomic import atomic_path
from forcediff.model.frozen import FEATURE_KEYS, crop_at
from forcediff.model.pretrained import state_digest

CACHE_VERSION = 1
CHUNK_FRAMES = 256
"""Frames encoded per forward pass while the cache is built."""


def cache_dir(buffer_path) -> Path:
    """``<buffer_path>.features`` beside the buffer."""
    p = Path(buffer_path)
    return p.with_name(p.name + ".features")


def cache_key(obs_encoder, raw: str, buffer) -> dict:
    """What the cached features of ``raw`` ("camera" or "tactile") depend on (plain JSON data)."""
    enc = obs_encoder.camera if raw == "camera" else obs_encoder.tactile
    key = {"version": CACHE_VERSION, "encoder": raw, "digest": state_digest(enc.state_dict()),
           "n_steps": int(buffer.n_steps),
           "episode_ends": hashlib.sha256(np.asarray(buffer.episode_ends, np.int64).tobytes()
                                          ).hexdigest()[:16]}
    if raw == "camera":
        key.update(resize=list(obs_encoder.camera_resize or []), crop_size=list(obs_encoder.crop_size),
                   crop_offsets=obs_encoder.crop_offsets.tolist())
    else:
        key.update(upsample=list(enc.upsample_to or []))
    return key


@torch.no_grad()
def encode_frames(policy, raw: str, frames: np.ndarray) -> np.ndarray:
    """Features of raw schema frames: camera (N, 128, 128, 3) uint8 -> (N, K, D) at each of the
    K fixed crops; tactile (N, 2, 49, 3) N -> (N, D). The policy's own normalisation and encoder."""
    from forcediff.tactile import tactile_image_torch

    enc, dev = policy.obs_encoder, policy.device
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(dev)
    if raw == "tactile":
        img = policy.normalizer.normalize("tactile", tactile_image_torch(x)).permute(0, 3, 1, 2)
        return enc.tactile(img).float().cpu().numpy()
    cam = enc.resize_camera(policy.normalizer.normalize("camera", x).permute(0, 3, 1, 2))
    n = cam.shape[0]
    out = [enc.camera(crop_at(cam, off.expand(n, 2), enc.crop_size)) for off in enc.crop_offsets]
    return torch.stack(out, 1).float().cpu().numpy()


def compute_features(policy, raw: str, buffer, progress: bool = True, start: int = 0) -> np.ndarray:
    """The features of ``raw`` (:func:`encode_frames`) of the buffer's steps ``start`` .. its
    last, (n_steps - start, ...), in chunks of :data:`CHUNK_FRAMES` frames, with a progress bar."""
    from tqdm.auto import tqdm

    arr = buffer.zarr_array(raw)
    n = int(buffer.n_steps)
    was = policy.training
    policy.eval()
    parts = []
    for s in tqdm(range(start, n, CHUNK_FRAMES), desc=f"{raw} features", disable=not progress, leave=False):
        parts.append(encode_frames(policy, raw, arr[s:min(n, s + CHUNK_FRAMES)]))
    policy.train(was)
    return np.concatenate(parts) if parts else np.zeros((0,), np.float32)


BUFFER_FIELDS = ("n_steps", "episode_ends")
"""The parts of a cache key that describe the buffer (the rest describe the encoder and its input)."""


def _read_cache(path: Path) -> tuple[dict, np.ndarray, np.ndarray | None] | None:
    """(key, features, the buffer's episode_ends when cached) of a cache file, or None when it
    is missing or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            ends = z["episode_ends"] if "episode_ends" in z.files else None
            return json.loads(str(z["key"])), z["features"], ends
    except (OSError, ValueError, KeyError):
        return None


def cached_prefix(cached: tuple[dict, np.ndarray, np.ndarray | None] | None, key: dict,
                  episode_ends: np.ndarray) -> np.ndarray | None:
    """The cached features still valid for a buffer that has grown from the cached one by
    appended episodes: same encoder and geometry, the cached ``episode_ends`` a prefix of the
    buffer's. None when nothing can be kept."""
    if cached is None:
        return None
    old_key, feats, old_ends = cached
    same_encoder = {k: v for k, v in old_key.items() if k not in BUFFER_FIELDS} == {
        k: v for k, v in key.items() if k not in BUFFER_FIELDS}
    if not same_encoder or old_ends is None or len(old_ends) > len(episode_ends):
        return None
    if not len(old_ends) or not np.array_equal(old_ends, episode_ends[: len(old_ends)]):
        return None                            # nothing cached to keep, or other boundaries
    return feats if len(feats) == int(old_ends[-1]) else None


def load_or_compute(policy, raw: str, buffer, buffer_path, progress: bool = True) -> tuple[np.ndarray, bool]:
    """(features of ``raw`` for every buffer step, whether any were computed now): the cache
    file when its key is the policy's; the cached rows plus the new episodes' when the buffer
    has grown by appended episodes; else all computed. What was computed is written (replacing
    the earlier file)."""
    key = cache_key(policy.obs_encoder, raw, buffer)
    path = cache_dir(buffer_path) / f"{raw}.npz"
    cached = _read_cache(path)
    if cached is not None and cached[0] == key:
        return cached[1], False
    ends = np.asarray(buffer.episode_ends, np.int64)
    kept = cached_prefix(cached, key, ends)
    if kept is not None:
        # kept is not the whole buffer (the key would have matched): new frames follow it
        feats = np.concatenate([kept, compute_features(policy, raw, buffer, progress, start=len(kept))
                                .astype(np.float32)])
    else:
        feats = compute_features(policy, raw, buffer, progress).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, features=feats, key=np.array(json.dumps(key, sort_keys=True)), episode_ends=ends)
    return feats, True


def frozen_keys(policy) -> list[str]:
    """The raw keys ("camera", "tactile") whose encoder the policy has frozen."""
    enc = getattr(policy, "obs_encoder", None)
    if enc is None:
        return []
    return [k for k, on in (("camera", getattr(enc, "freeze_camera", False)),
                            ("tactile", getattr(enc, "freeze_tactile", False))) if on]


def cached_inputs(policy, buffer, buffer_path, progress: bool = True
                  ) -> tuple[dict[str, np.ndarray], list[str]]:
    """(dataset ``extra`` arrays ``{"camera_feature": (n_steps, K, D), ...}``, the raw keys they
    replace) for the policy's frozen encoders; ``({}, [])`` when none is frozen."""
    extra, replaced = {}, []
    for raw in frozen_keys(policy):
        extra[FEATURE_KEYS[raw]], _ = load_or_compute(policy, raw, buffer, buffer_path, progress)
        replaced.append(raw)
    return extra, replaced
