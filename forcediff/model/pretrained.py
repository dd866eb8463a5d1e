"""Encoder weight files: a ResNet-18 trunk pre-trained on simulated frames, saved pickle-free.

A file pair per encoder (``camera`` or ``tactile``), written by ``forcediff-pretrain``
(``python experiments/pretrain_encoders.py``, :mod:`forcediff.pretrain`):

    data/encoders/camera.safetensors   the trunk's tensors in torchvision ``resnet18`` names
                                       (``conv1.weight``, ``bn1.weight`` (GroupNorm),
                                       ``layer1.0.conv1.weight`` ...; no ``fc``)
    data/encoders/camera.json          what it was trained on (frames, scenes, seeds, input
                                       geometry), its held-out label errors and the digest

The **digest** (:func:`state_digest`) is the SHA-256 of the tensors (names, dtypes, shapes and
bytes, in name order); it is stored in the safetensors metadata and in the JSON, checked on
load, and recorded by the policy that starts from the file (``DiffusionPolicy.config``'s
``camera_init`` / ``tactile_init``), so an export says which weights it started from.

``policy.camera_pretrained=sim`` loads ``camera_pretrained_path`` (default
:func:`default_path`); the file's input geometry (``camera_resize``, ``crop_size``; the tactile
upsampling) must be the policy's, since features learnt at one resolution do not transfer to
another.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import torch

from forcediff.atomic import atomic_path, write_json_atomic

ENCODER_NAMES: tuple[str, ...] = ("camera", "tactile")
DEFAULT_DIR = Path("data") / "encoders"
"""Where ``forcediff-pretrain`` writes by default (relative to the working directory; not in git)."""
PRETRAIN_COMMAND = "forcediff-pretrain (or: python experiments/pretrain_encoders.py)"
FORMAT = "forcediff-encoder"
FORMAT_VERSION = 1
TRUNK_NAMES: tuple[str, ...] = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")
"""torchvision's names of the trunk's children, in order (the encoder's ``trunk`` Sequential)."""


class EncoderWeightsError(FileNotFoundError):
    """An encoder weight file is missing, damaged or made for another input geometry."""


def default_path(encoder: str) -> Path:
    """``data/encoders/<encoder>.safetensors``."""
    if encoder not in ENCODER_NAMES:
        raise ValueError(f"encoder must be one of {ENCODER_NAMES}, got {encoder!r}")
    return DEFAULT_DIR / f"{encoder}.safetensors"


def info_path(weights: str | os.PathLike) -> Path:
    """The JSON beside a weights file (same stem, ``.json``)."""
    return Path(weights).with_suffix(".json")


def state_digest(state: Mapping[str, torch.Tensor]) -> str:
    """``sha256:<hex>`` of the tensors: each name, dtype, shape and its bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().to("cpu").clone(memory_format=torch.contiguous_format)
        h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()


def trunk_state(trunk: torch.nn.Module) -> dict[str, torch.Tensor]:
    """An encoder's ``trunk`` (Sequential of :data:`TRUNK_NAMES`) -> torchvision-named tensors."""
    out = {}
    for key, t in trunk.state_dict().items():
        idx, rest = key.split(".", 1)
        out[f"{TRUNK_NAMES[int(idx)]}.{rest}"] = t.detach().to("cpu", torch.float32).clone(
            memory_format=torch.contiguous_format)
    return out


def to_trunk_keys(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Inverse of :func:`trunk_state`: torchvision names -> the trunk Sequential's keys."""
    index = {n: i for i, n in enumerate(TRUNK_NAMES)}
    out = {}
    for key, t in state.items():
        head, rest = key.split(".", 1)
        if head not in index:
            raise KeyError(key)
        out[f"{index[head]}.{rest}"] = t
    return out


def save_encoder(path: str | os.PathLike, encoder: str, trunk: torch.nn.Module,
                 info: Mapping[str, Any]) -> str:
    """Write ``path`` (safetensors, the trunk's tensors) and its JSON (``info`` plus format,
    encoder name and digest), each atomically, the JSON last. Returns the digest."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = trunk_state(trunk)
    digest = state_digest(state)
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT, "encoder": encoder, "digest": digest})
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "encoder": encoder, "digest": digest,
            "weights": path.name, **dict(info)}
    write_json_atomic(info_path(path), _finite(meta), allow_nan=False)
    return digest


def _finite(v):
    """Plain JSON data: numbers as floats/ints, NaN/inf as None, recursively."""
    if isinstance(v, dict):
        return {str(k): _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load_encoder(path: str | os.PathLike | None, encoder: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(torchvision-named trunk tensors, the JSON info) of an encoder file, digest checked.

    Raises:
        EncoderWeightsError: one line naming the file: missing (and the command that makes it),
            of another encoder, or whose tensors do not match their digest.
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    p = Path(path) if path else default_path(encoder)
    if not p.is_file():
        raise EncoderWeightsError(f"policy.{encoder}_pretrained=sim: no encoder weights at {p}; make them "
                                  f"with {PRETRAIN_COMMAND} or set policy.{encoder}_pretrained_path")
    try:
        with safe_open(str(p), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(p))
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file
        raise EncoderWeightsError(f"{p}: not a readable safetensors encoder file ({type(e).__name__}: "
                                  f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
    if meta.get("format") != FORMAT or meta.get("encoder") != encoder:
        raise EncoderWeightsError(f"{p}: not a forcediff {encoder} encoder file (metadata {meta})")
    digest = state_digest(state)
    if digest != meta.get("digest"):
        raise EncoderWeightsError(f"{p}: its tensors do not match the digest it records (damaged file)")
    ip = info_path(p)
    info = json.loads(ip.read_text()) if ip.is_file() else {"digest": digest}
    if info.get("digest") != digest:
        raise EncoderWeightsError(f"{ip}: records digest {info.get('digest')}, the weights have {digest}")
    return state, info


def check_geometry(info: Mapping[str, Any], path, encoder: str, geometry: Mapping[str, Any]) -> None:
    """Refuse a file trained at another input geometry (``geometry``: the policy's, e.g.
    ``{"camera_resize": [64, 64], "crop_size": [58, 58]}``), naming both."""
    got = dict(info.get("input", {}))
    want = {k: (list(v) if v is not None else None) for k, v in geometry.items()}
    diff = {k: (got.get(k), v) for k, v in want.items() if k in got and got.get(k) != v}
    if diff:
        raise EncoderWeightsError(f"{path}: the {encoder} encoder was pre-trained at {got}, the policy "
                                  f"uses {want}; pre-train at this geometry ({PRETRAIN_COMMAND} with "
                                  f"the same policy keys) or choose the matching policy keys")


def encoder_init(obs_encoder) -> dict[str, dict | None]:
    """``{"camera_init": record, "tactile_init": record}`` of an ObsEncoder's encoders (None:
    random initialisation), the policy config's record of the weights it started from."""
    tactile = getattr(obs_encoder, "tactile", None)
    return {"camera_init": obs_encoder.camera.init, "tactile_init": None if tactile is None else tactile.init}


def encoder_records(policy) -> dict[str, dict | None]:
    """``{"camera_init": record, "tactile_init": record}`` of a built policy's config (a
    :class:`~forcediff.model.policy_config.DiffusionPolicyConfig` or a dict; None: random, or a
    policy that keeps no records)."""
    config = getattr(policy, "config", None)
    get = config.get if isinstance(config, dict) else lambda k: getattr(config, k, None)
    return {k: get(k) for k in ("camera_init", "tactile_init")}


def record_init(policy_cfg, policy) -> bool:
    """Write the policy's encoder records (``camera_init``, ``tactile_init`` of its config, when
    set) into its config block ``policy_cfg`` (an OmegaConf node), so that a checkpoint's stored
    config rebuilds the policy without the weight files; whether anything was written."""
    from omegaconf import open_dict

    records = {k: v for k, v in encoder_records(policy).items() if v is not None}
    with open_dict(policy_cfg):
        for k, v in records.items():
            policy_cfg[k] = dict(v)
    return bool(records)
