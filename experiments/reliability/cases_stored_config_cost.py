"""Stored configs that cost too much to read, or hold impossible values: a 2 KB YAML alias bomb in
a ``.pt`` checkpoint's ``config_yaml`` (kept ``load_policy`` busy past 60 s), a 5000-digit
integer or 100,000-deep nesting there, in a safetensors header or in an export's
``config.json`` (a raw ValueError / RecursionError), ``NaN`` in ``config.json``, and
``ddim_eta: NaN`` / ``inf`` in a checkpoint or an export (loaded, then eval.py died).

*Refused cleanly*: ``CheckpointError`` naming the file, in under 2 s, from the bounds of
``forcediff.stored.limits`` (size, nesting, values after alias expansion, number
length) or from the policy's own check of its sampling values. *Data lost*: the file loaded.
"""

from __future__ import annotations

import functools
import hashlib
import shutil
import struct
import tempfile
import time
from pathlib import Path

import torch
import yaml

CLASS_NAME = "stored config cost"
MODS = {"wrench": True, "tactile": False}
TINY = {"down_dims": [16, 32], "crop_size": [32, 32], "num_inference_steps": 2}
FAST_S = 2.0


@functools.lru_cache(maxsize=None)
def _policy():
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    return DiffusionPolicy(MODS, **TINY)


def _tmp() -> Path:
    return Path(tempfile.mkdtemp(prefix="forcediff_reliability_cost_"))


def _checkpoint(config_yaml: str) -> Path:
    from forcediff.workspace.checkpoint import save_checkpoint

    return save_checkpoint({"config_yaml": config_yaml, "modalities": MODS,
                            "model": _policy().state_dict(), "ema_model": None, "shapes": {}},
                           _tmp() / "c.pt")


@functools.lru_cache(maxsize=None)
def _export() -> Path:
    from forcediff.model.export import save_policy

    return save_policy(_policy(), _tmp() / "export")


def _forged_config(text: bytes) -> Path:
    """An export whose config.json is ``text`` with digests recomputed (as a forger would)."""
    from safetensors.torch import save as st_save

    from forcediff.model.export import read_export
    from forcediff.workspace.checkpoint import payload_digest

    ex = read_export(_export())
    out = _tmp() / "forged"
    out.mkdir()
    meta = {"format": "pt", "forcediff_format": "forcediff-policy", "format_version": "1",
            "config_sha256": hashlib.sha256(text).hexdigest(), "tensors_sha256": payload_digest(ex.state)}
    (out / "model.safetensors").write_bytes(st_save(dict(ex.state), metadata=meta))
    (out / "config.json").write_bytes(text)
    return out


def _header_edit(edit) -> Path:
    out = _tmp() / "hdr"
    shutil.copytree(_export(), out)
    raw = (out / "model.safetensors").read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = edit(raw[8:8 + n].rstrip())
    (out / "model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + raw[8 + n:])
    return out


def _bomb() -> str:
    lines = ["a0: &a0 [" + ", ".join(["lol"] * 9) + "]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    return "\n".join(lines) + "\npolicy: {}\n"


def _refused(make, needle: str):
    def run() -> str:
        from forcediff.workspace.checkpoint import CheckpointError
        from forcediff.workspace.export import load_policy

        path = make()
        t = time.perf_counter()
        try:
            load_policy(path)
        except CheckpointError as e:
            took = time.perf_counter() - t
            if needle not in str(e) or str(path) not in str(e):
                raise AssertionError(f"error does not name {needle!r} and the file: {e}") from e
            if took > FAST_S or "\n" in str(e):
                raise AssertionError(f"refused after {took:.1f} s / on several lines: {e}") from e
            return "fine"
        return "lost"
    return run


def _policy_block(**values) -> str:
    return yaml.safe_dump({"policy": {"_target_": "forcediff.model.policy.DiffusionPolicy",
                                      "modalities": MODS,
                                      **TINY, **values}})


def _config_edit(old: bytes, new: bytes):
    def make():
        text = (_export() / "config.json").read_bytes()
        assert old in text
        return _forged_config(text.replace(old, new))
    return make


def cases():
    deep = b"[" * 100_000 + b"]" * 100_000
    return [
        ("checkpoint config_yaml alias bomb (2 KB)", _refused(lambda: _checkpoint(_bomb()), "alias")),
        ("checkpoint config_yaml 5000-digit integer",
         _refused(lambda: _checkpoint("seed: " + "9" * 5000 + "\n"), "5000 characters")),
        ("checkpoint config_yaml 100,000-deep nesting",
         _refused(lambda: _checkpoint("x: " + "[" * 100_000 + "\n"), "levels deep")),
        ("checkpoint ddim_eta NaN", _refused(lambda: _checkpoint(_policy_block(ddim_eta=float("nan"))),
                                             "ddim_eta")),
        ("checkpoint ddim_eta -1", _refused(lambda: _checkpoint(_policy_block(ddim_eta=-1.0)), "ddim_eta")),
        ("safetensors header 5000-digit integer",
         _refused(lambda: _header_edit(lambda h: h[:-1] + b', "x": ' + b"9" * 5000 + b"}"),
                  "5000 characters")),
        ("safetensors header 100,000-deep nesting",
         _refused(lambda: _header_edit(lambda h: h[:-1] + b', "x": ' + deep + b"}"), "levels deep")),
        ("config.json 5000-digit integer",
         _refused(_config_edit(b'"ddim_eta": 0.0', b'"ddim_eta": ' + b"1" * 5000), "5000 characters")),
        ("config.json 100,000-deep nesting",
         _refused(_config_edit(b'"ddim_eta": 0.0', b'"ddim_eta": 0.0, "x": ' + deep), "levels deep")),
        ("config.json ddim_eta NaN", _refused(_config_edit(b'"ddim_eta": 0.0', b'"ddim_eta": NaN'), "NaN")),
        ("config.json ddim_eta 1e400 (inf)",
         _refused(_config_edit(b'"ddim_eta": 0.0', b'"ddim_eta": 1e400'), "ddim_eta")),
        ("config.json num_inference_steps 0",
         _refused(_config_edit(b'"num_inference_steps": 2', b'"num_inference_steps": 0'),
                  "num_inference_steps")),
    ]
