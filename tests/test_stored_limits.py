"""What a stored config may cost is bounded before it is parsed: a YAML alias bomb in a
``.pt`` checkpoint's config_yaml, a 5000-digit integer or 100,000-deep nesting in a
safetensors header or config.json are one CheckpointError naming the file, in well under a
second; an impossible sampling value (ddim_eta NaN / inf / 5) is refused at load, not in eval."""

from __future__ import annotations

import functools
import json
import struct
import time

import pytest
import torch
import yaml

from forcediff.model.export import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    load_exported_policy,
    read_export,
    save_policy,
)
from forcediff.model.policy import DiffusionPolicy
from forcediff.stored.limits import (
    MAX_DEPTH,
    MAX_NODES,
    StoredConfigError,
    check_yaml_cost,
    json_depth,
    load_json_bounded,
)
from forcediff.workspace.checkpoint import CheckpointError, load_policy, save_checkpoint, stored_config

MODS = {"wrench": True, "tactile": False}
TINY = dict(down_dims=[16, 32], crop_size=[32, 32], num_inference_steps=2)
FAST_S = 2.0
"""A refusal must come well before anything is built (seconds; the bomb took > 60 s)."""


def alias_bomb(levels: int = 9, width: int = 9) -> str:
    """"Billion laughs": ``width ** levels`` scalars from a document of ~40 * levels bytes."""
    out = ["a0: &a0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, levels):
        out.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return "\n".join(out) + "\n"


@functools.lru_cache(maxsize=None)
def _weights() -> dict:
    torch.manual_seed(0)
    return DiffusionPolicy(MODS, **TINY).state_dict()


def _ckpt(path, config_yaml: str):
    return save_checkpoint({"config_yaml": config_yaml, "modalities": MODS, "model": _weights(),
                            "ema_model": None, "shapes": {}}, path)


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    p = DiffusionPolicy(MODS, **TINY)
    p.load_state_dict(_weights())
    return save_policy(p, tmp_path_factory.mktemp("ex") / "policy")


def _timed_refusal(fn, match: str):
    t = time.perf_counter()
    with pytest.raises(CheckpointError, match=match) as err:
        fn()
    assert time.perf_counter() - t < FAST_S
    assert "\n" not in str(err.value)
    return str(err.value)


# ----------------------------------------------------------------------------- .pt config_yaml
def test_yaml_alias_bomb_in_a_checkpoint_is_refused_before_it_is_built(tmp_path):
    bomb = alias_bomb()
    assert len(bomb) < 2500
    path = _ckpt(tmp_path / "bomb.pt", bomb + "policy: {}\n")
    msg = _timed_refusal(lambda: load_policy(path), "alias")
    assert str(path) in msg and "config_yaml" in msg


@pytest.mark.parametrize("text, what", [
    ("seed: " + "9" * 5000 + "\n", "number of 5000 characters"),
    ("x: " + "[" * 100_000 + "\n", f"nested 100000 levels deep, more than the {MAX_DEPTH}"),
    ("x: " + "{a: " * 2000 + "1" + "}" * 2000 + "\n", f"nested 2000 levels deep, more than the {MAX_DEPTH}"),
])
def test_huge_numbers_and_deep_nesting_in_config_yaml_are_one_line(tmp_path, text, what):
    path = _ckpt(tmp_path / "c.pt", text)
    _timed_refusal(lambda: load_policy(path), what)


def test_block_nesting_is_bounded_from_the_events():
    text = "".join("  " * i + f"k{i}:\n" for i in range(80)) + "  " * 80 + "v: 1\n"
    with pytest.raises(StoredConfigError, match=f"nested more than {MAX_DEPTH} levels deep"):
        check_yaml_cost(text, "block")
    check_yaml_cost("".join("  " * i + f"k{i}:\n" for i in range(10)) + "  " * 10 + "v: 1\n", "ok")


def test_the_node_bound_counts_expanded_aliases_exactly():
    # 3 ** 8 = 6561 scalars + 3 ** 7 + ... containers: under the bound; 3 ** 9 is over
    check_yaml_cost(alias_bomb(levels=8, width=3), "ok")
    with pytest.raises(StoredConfigError, match=str(MAX_NODES)):
        check_yaml_cost(alias_bomb(levels=10, width=3), "over")
    check_yaml_cost("a: &x {b: 1}\nc: *x\nd: '" + "9" * 500 + "'\n", "quoted digits are a string")


def test_a_real_training_config_passes_the_bounds(tmp_path):
    from conftest import compose_train_config
    from omegaconf import OmegaConf

    import forcediff.workspace.config  # noqa: F401  (registers train_schema)

    text = OmegaConf.to_yaml(compose_train_config(["+ablation=wrench", "scale=paper"]), resolve=True)
    check_yaml_cost(text, "real")
    assert stored_config({"config_yaml": text})["seed"] == 0


# ----------------------------------------------------------------------------- exports (JSON)
def _with_header(raw: bytes, header: bytes) -> bytes:
    n = struct.unpack("<Q", raw[:8])[0]
    return struct.pack("<Q", len(header)) + header + raw[8 + n:]


@pytest.mark.parametrize("inject, what", [
    (lambda h: h[:-1] + b', "x": ' + b"9" * 5000 + b"}", "number of 5000 characters"),
    (lambda h: h[:-1] + b', "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "100001 levels deep"),
])
def test_safetensors_header_bombs_are_one_line(export_dir, tmp_path, inject, what):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(export_dir, bad)
    raw = (bad / WEIGHTS_FILE).read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    (bad / WEIGHTS_FILE).write_bytes(_with_header(raw, inject(raw[8:8 + n].rstrip())))
    msg = _timed_refusal(lambda: read_export(bad), what)
    assert str(bad) in msg and WEIGHTS_FILE in msg


@functools.lru_cache(maxsize=None)
def _export_parts(export_dir) -> tuple:
    from forcediff.workspace.checkpoint import payload_digest

    ex = read_export(export_dir)
    return ex.state, payload_digest(ex.state)


def _forged_config(export_dir, tmp_path, text: bytes):
    """An export whose config.json is ``text``, digests recomputed (as a forger would)."""
    import hashlib

    from safetensors.torch import save as st_save

    state, digest = _export_parts(export_dir)
    out = tmp_path / "forged"
    out.mkdir()
    meta = {"format": "pt", "forcediff_format": "forcediff-policy", "format_version": "1",
            "config_sha256": hashlib.sha256(text).hexdigest(), "tensors_sha256": digest}
    (out / WEIGHTS_FILE).write_bytes(st_save(dict(state), metadata=meta))
    (out / CONFIG_FILE).write_bytes(text)
    return out


def _header(folder) -> bytes:
    raw = (folder / WEIGHTS_FILE).read_bytes()
    return raw[8:8 + struct.unpack("<Q", raw[:8])[0]]


@pytest.mark.parametrize("edit, what", [
    (lambda t: t.replace(b'"ddim_eta": 0.0', b'"ddim_eta": ' + b"1" * 5000), "number of 5000 characters"),
    (lambda t: t[:-2] + b', "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}\n", "levels deep"),
    (lambda t: t.replace(b'"ddim_eta": 0.0', b'"ddim_eta": NaN'), "NaN"),
    (lambda t: t.replace(b'"ddim_eta": 0.0', b'"ddim_eta": 1e400'), "ddim_eta"),     # inf
    (lambda t: t.replace(b'"ddim_eta": 0.0', b'"ddim_eta": 5'), "ddim_eta"),
    (lambda t: t.replace(b'"num_inference_steps": 2', b'"num_inference_steps": 0'), "num_inference_steps"),
])
def test_forged_config_json_is_refused_at_load_naming_the_value(export_dir, tmp_path, edit, what):
    text = (export_dir / CONFIG_FILE).read_bytes()
    forged = edit(text)
    assert forged != text
    out = _forged_config(export_dir, tmp_path, forged)
    msg = _timed_refusal(lambda: load_exported_policy(out), what)
    assert str(out) in msg


def test_ddim_eta_nan_in_a_checkpoint_is_refused_at_load(tmp_path):
    block = {"_target_": "forcediff.model.policy.DiffusionPolicy", "modalities": MODS, **TINY,
             "ddim_eta": float("nan")}
    path = _ckpt(tmp_path / "nan.pt", yaml.safe_dump({"policy": block}))
    _timed_refusal(lambda: load_policy(path), r"ddim_eta=nan must be a finite number in \[0, 1\]")


def test_bounded_json_parses_what_forcediff_writes(export_dir):
    cfg = load_json_bounded((export_dir / CONFIG_FILE).read_bytes(), "c")
    assert cfg == json.loads((export_dir / CONFIG_FILE).read_text())
    assert json_depth(b'{"a": "[[[[", "b": [[1]]}') == 3      # brackets in strings do not count
    assert load_json_bounded(b'{"big": 12345678901234567890, "f": -1.5e-3}', "c") == \
        {"big": 12345678901234567890, "f": -1.5e-3}
