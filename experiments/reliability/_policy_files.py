"""Shared by the checkpoint / export / target / eval-resume case modules: a small registered
policy, real ``.pt`` checkpoints and export folders on disk, and byte-level edits."""

from __future__ import annotations

import hashlib
import json
import struct
import tempfile
import zipfile
from pathlib import Path

import torch
from torch import nn

from forcediff.workspace.checkpoint import payload_digest, save_checkpoint
from forcediff.workspace.export import CONFIG_FILE, WEIGHTS_FILE, save_policy
from forcediff.workspace.targets import register_target

MODS = {"wrench": True, "tactile": False}


@register_target(name="reliability.CasePolicy")
class CasePolicy(nn.Module):
    """A small policy with parameters and a normaliser-like buffer."""

    def __init__(self, modalities, width: int = 8):
        super().__init__()
        self.modalities = dict(modalities)
        self.config = {"modalities": dict(modalities), "width": width}
        torch.manual_seed(width)
        self.net = nn.Linear(6, width)
        self.register_buffer("scale", torch.linspace(0.5, 2.0, 6))


BLOCK = {"_target_": "reliability.CasePolicy", "modalities": MODS, "width": 8}


def workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="forcediff_reliability_"))


def write_checkpoint(path: Path, policy_block: dict | None = None, env: dict | None = None) -> Path:
    """A real checkpoint (as train.py writes it) of :class:`CasePolicy`, with a valid digest."""
    import yaml

    p = CasePolicy(MODS)
    cfg = {"policy": policy_block or BLOCK, "task": {"env": env}}
    return save_checkpoint({"config_yaml": yaml.safe_dump(cfg), "modalities": MODS, "model": p.state_dict(),
                            "ema_model": p.state_dict(), "shapes": {},
                            "progress": {"epoch": 1, "global_step": 1, "best_val_loss": 0.1}}, path)


def write_export(path: Path, width: int = 8) -> Path:
    return save_policy(CasePolicy(MODS, width=width), path, env={"_target_": "forcediff.sim.env.CabinetEnv"})


def forge_export(path: Path, policy_block: dict | None = None, env: dict | None = None) -> Path:
    """Rewrite an export's config as an attacker would, digests recomputed (they are no signature)."""
    from safetensors.torch import load_file, save_file

    cfg = json.loads((path / CONFIG_FILE).read_text())
    if policy_block is not None:
        cfg["policy"] = policy_block
    if env is not None:
        cfg["env"] = env
    raw = json.dumps(cfg).encode()
    (path / CONFIG_FILE).write_bytes(raw)
    state = load_file(path / WEIGHTS_FILE)
    save_file(state, path / WEIGHTS_FILE, metadata={
        "format": "pt", "forcediff_format": "forcediff-policy", "format_version": "1",
        "config_sha256": hashlib.sha256(raw).hexdigest(), "tensors_sha256": payload_digest(state)})
    return path


def same_export(a, b) -> bool:
    """Two read exports hold the same config and the same tensors (dtype and values)."""
    import torch

    return a.config == b.config and a.state.keys() == b.state.keys() and all(
        a.state[k].dtype == b.state[k].dtype and torch.equal(a.state[k], b.state[k]) for k in a.state)


def same_payload(a, b) -> bool:
    """Two loaded checkpoint payloads are identical (tensors by dtype and value)."""
    import torch

    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_payload(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_payload(x, y) for x, y in zip(a, b))
    return a == b


def pickle_offset(path: Path) -> int:
    """Byte offset of the pickled payload (``data.pkl``) inside a torch zip checkpoint."""
    return _member_offset(path, "data.pkl")


def tensor_offset(path: Path) -> int:
    """Byte offset of the first tensor's data inside a torch zip checkpoint."""
    return _member_offset(path, "/data/")


def _member_offset(path: Path, part: str) -> int:
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if part in i.filename)
    n, m = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    return info.header_offset + 30 + n + m


def xor(data: bytes, offset: int, n: int, mask: int = 0x5A) -> bytes:
    return data[:offset] + bytes(b ^ mask for b in data[offset:offset + n]) + data[offset + n:]
