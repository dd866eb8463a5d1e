"""Exports from training checkpoints, and loading either kind of policy file.

The export format itself (``config.json`` + ``model.safetensors``, pickle-free, verified on
load) is the policy's own: :mod:`forcediff.model.export` writes and reads it. Here:
:func:`export_checkpoint` turns a ``.pt`` training checkpoint (:mod:`forcediff.workspace.checkpoint`,
kept for exact resume) into an export, :func:`load_policy` loads a policy from either kind of
file, :func:`policy_source` reads what evaluation needs from either without building anything.

``python -m forcediff.workspace.export CKPT DIR [--dtype bfloat16|int8]`` converts a checkpoint.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from forcediff.model.export import (
    STORAGE_DTYPES,
    load_exported_policy,
    read_export,
    rebuild_policy,
    save_policy,
)
from forcediff.workspace.checkpoint import CheckpointError, content_id, load_checkpoint, stored_config


def export_checkpoint(checkpoint: str | os.PathLike, path: str | os.PathLike, dtype: str = "float32",
                      use_ema: bool = True) -> Path:
    """Convert a ``.pt`` training checkpoint into an export folder (EMA weights by default)."""
    data = load_checkpoint(checkpoint)
    cfg = stored_config(data, checkpoint)
    ema = use_ema and data.get("ema_model") is not None
    policy = rebuild_policy(cfg.get("policy"), data["modalities"], data["ema_model" if ema else "model"],
                            checkpoint)
    env = (cfg.get("task") or {}).get("env") if isinstance(cfg.get("task"), dict) else None
    prog = data.get("progress") or {}
    source = {"checkpoint": str(checkpoint), "checkpoint_id": content_id(data),
              "epoch": int(prog.get("epoch", -1)), "global_step": int(prog.get("global_step", -1)),
              "val_loss": _finite_or_none((data.get("metrics") or {}).get("val_loss"))}
    return save_policy(policy, path, dtype=dtype, env=env, source=source, weights="ema" if ema else "model")


def _finite_or_none(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if x == x and abs(x) != float("inf") else None


def is_export(path: str | os.PathLike) -> bool:
    """True when ``path`` is a folder (an export), False for a file (a ``.pt`` checkpoint)."""
    return Path(path).is_dir()


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu", expect: type | None = None):
    """A ready policy from an export folder or a ``.pt`` checkpoint (EMA weights); ``expect``: a
    class the stored policy must be (checked before anything is built), or None."""
    from forcediff.workspace.checkpoint import load_policy as load_pt

    if is_export(path):
        return load_exported_policy(path, device, expect)
    return load_pt(path, device=device, expect=expect)


# ----------------------------------------------------------------------------- what eval reads
@dataclass(frozen=True)
class PolicySource:
    """What evaluation needs from a checkpoint or an export, read and verified once."""

    path: str
    kind: str                       # "checkpoint" | "export"
    modalities: dict[str, bool]
    epoch: int
    content_id: str                 # equal ids = equal policies, wherever the files live
    env: dict[str, Any] | None      # the training task's env block (untrusted: build with StoredSpec)
    mask_input: bool = False        # the policy sees its applied mask (the modality-dropout policy)


def policy_source(path: str | os.PathLike) -> PolicySource:
    """Read a ``.pt`` checkpoint or an export folder (safely; builds nothing)."""
    if is_export(path):
        ex = read_export(path)
        c = ex.config
        epoch = c.get("source", {}).get("epoch", -1) if isinstance(c.get("source"), dict) else -1
        return PolicySource(str(path), "export", dict(c["modalities"]),
                            int(epoch) if isinstance(epoch, int) else -1, ex.content_id, c.get("env"),
                            _mask_input(c.get("policy")))
    data = load_checkpoint(path)
    cfg = stored_config(data, path)
    task = cfg.get("task")
    env = task.get("env") if isinstance(task, dict) else None
    if env is not None and not isinstance(env, dict):
        raise CheckpointError(f"checkpoint {path}: task.env must be null or a _target_ block")
    prog = data.get("progress")
    epoch = prog.get("epoch", -1) if isinstance(prog, dict) else -1
    return PolicySource(str(path), "checkpoint", dict(data["modalities"]),
                        int(epoch) if isinstance(epoch, int) else -1, content_id(data), env,
                        _mask_input(cfg.get("policy")))


def _mask_input(block) -> bool:
    """Whether a stored policy block builds a policy with a mask input (``mask_input: true``)."""
    return isinstance(block, dict) and block.get("mask_input") is True


def main(argv: list[str] | None = None) -> None:
    """``python -m forcediff.workspace.export CKPT DIR [--dtype bfloat16|int8] [--no-ema]``."""
    import argparse

    ap = argparse.ArgumentParser(description="Export a .pt training checkpoint as config.json + "
                                             "model.safetensors (pickle-free).")
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--dtype", default="float32", choices=list(STORAGE_DTYPES))
    ap.add_argument("--no-ema", action="store_true", help="export the raw weights, not the EMA copy")
    a = ap.parse_args(argv)
    out = export_checkpoint(a.checkpoint, a.out, dtype=a.dtype, use_ema=not a.no_ema)
    size = sum(f.stat().st_size for f in out.iterdir() if f.is_file())
    print(f"exported {a.checkpoint} -> {out} ({size / 1e6:.1f} MB, {a.dtype})")


if __name__ == "__main__":
    main()
