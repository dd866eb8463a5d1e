"""Shared by the checkpoint / export / target / eval-resume case modules: a small registered
policy, real ``.pt`` checkpoints and export folders on disk, and byte-level edits."""

from __future__ import annotations

import struct
import tempfile
import zipfile
from pathlib import Path

import torch
from torch import nn

from forcediff.model.export import read_export, save_policy
from forcediff.model.export import write_export as write_export_files
from forcediff.stored.targets import register_target
from forcediff.workspace.checkpoint import same_payload, save_checkpoint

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
    ex = read_export(path)
    cfg = dict(ex.config)
    if policy_block is not None:
        cfg["policy"] = policy_block
    if env is not None:
        cfg["env"] = env
    return write_export_files(path, cfg, ex.state)


def same_export(a, b) -> bool:
    """Two read exports hold the same config and the same tensors (dtype and values)."""
    return same_payload(a.config, b.config) and same_payload(a.state, b.state)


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
