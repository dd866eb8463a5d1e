"""Training checkpoints: tensors and plain values only, written atomically, loaded safely.

Format (docs/checkpoints.md), one ``torch.save`` dict, readable with
``torch.load(path, weights_only=True)`` — no pickled code is ever executed:

=====================  ============================================================
key                    value
=====================  ============================================================
``format``             ``"forcediff-checkpoint"``
``format_version``     int (:data:`FORMAT_VERSION`)
``forcediff_version``  str; ``torch_version`` str
``config_yaml``        the resolved training config as a YAML string
``modalities``         ``{"wrench": bool, "tactile": bool}``
``model``              policy state_dict (weights + normaliser buffers)
``ema_model``          EMA policy state_dict, or None when EMA is off
``normalizer``         the normaliser's tensors (also inside ``model``), for inspection
``optimizer``          ``torch.optim.AdamW.state_dict()``
``lr_scheduler``       the LR schedule's state_dict
``ema_state``          ``{"optimization_step": int, "decay": float}``
``shapes``             per-key observation/action shapes, horizon, n_obs_steps, n_action_steps
``rng``                torch / cuda states as uint8 tensors, numpy and python states as ints
``progress``           ``{"epoch": int (epochs done), "global_step": int, "best_val_loss": float}``
``metrics``            plain floats of the last epoch (train_loss, val_loss, lr)
``integrity``          ``{"algorithm": "sha256", "digest": hex}`` of every other entry
                       (:func:`payload_digest`), checked on load (format version 2)
=====================  ============================================================

Loading never runs code and never accepts silently changed bytes: any file that cannot be read
(empty, truncated, text, another zip, pickled objects, flipped bytes, missing or mistyped keys)
raises :class:`CheckpointError` naming the path. Version-1 files (written before the digest
existed) still load, unverified, with a warning.

The policy is rebuilt from the stored ``policy`` block through the target registry
(:mod:`forcediff.stored.targets`), never by importing what the file names
(:func:`forcediff.model.export.rebuild_policy`, shared with exports).
"""

from __future__ import annotations

import glob
import os
import random
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from forcediff.atomic import atomic_path
from forcediff.stored.integrity import (
    DIGEST_ALGORITHM,
    INTEGRITY_KEY,
    CheckpointError,
    payload_digest,
)

FORMAT = "forcediff-checkpoint"
FORMAT_VERSION = 2
"""2: with the ``integrity`` digest. Version 1 (no digest) is still read, unverified."""
LEGACY_VERSIONS = (1,)
REQUIRED_KEYS = ("format", "format_version", "config_yaml", "modalities", "model", "shapes")


# ----------------------------------------------------------------------------- RNG states
def rng_state() -> dict[str, Any]:
    """Every RNG the training loop draws from, as tensors and ints (weights_only-safe)."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(np_state[0]), "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]),
                  "cached_gaussian": float(np_state[4])},
        "python": {"version": int(py_version), "internal": [int(x) for x in py_internal],
                   "gauss": None if py_gauss is None else float(py_gauss)},
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the states captured by :func:`rng_state`."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


# ----------------------------------------------------------------------------- save / load
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_PLAIN = (str, int, float, bool, type(None))


def check_plain(obj: Any, key: str = "checkpoint") -> None:
    """Refuse anything but tensors, str/int/float/bool/None, lists, tuples and str-keyed dicts
    (what ``torch.load(weights_only=True)`` reads), naming the offending key."""
    if isinstance(obj, torch.Tensor) or type(obj) in _PLAIN:
        return
    if type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            check_plain(v, f"{key}[{i}]")
        return
    if type(obj) in (dict, OrderedDict):
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise TypeError(f"{key}: dict key {k!r} of type {type(k).__name__} is not str or int")
            check_plain(v, f"{key}.{k}")
        return
    raise TypeError(f"{key}: {type(obj).__module__}.{type(obj).__qualname__} is not a tensor or plain "
                    "value; checkpoints hold tensors and plain values only")


def remove_stale_temp(path: str | os.PathLike) -> list[Path]:
    """Delete the temp files an interrupted :func:`save_checkpoint` / :func:`link_checkpoint`
    of ``path`` left beside it (``.latest.pt.*.tmp``, ``.latest.pt.*.link``); returns them."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    gone = []
    for p in path.parent.glob(f".{glob.escape(path.name)}.*"):
        if p.suffix in (".tmp", ".link") and p.is_file():
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def save_checkpoint(payload: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` to ``path`` atomically: temp file in the same directory, fsync, rename.

    A crash at any point leaves either the previous file or the new one, never a torn file;
    temp files of an earlier interrupted save are deleted first. The format, version and
    ``integrity`` keys are added here; the payload is checked with :func:`check_plain` first.
    """
    check_plain(dict(payload))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp(path)
    data = {**payload, "format": FORMAT, "format_version": FORMAT_VERSION}
    data.pop(INTEGRITY_KEY, None)
    data[INTEGRITY_KEY] = {"algorithm": DIGEST_ALGORITHM, "digest": payload_digest(data)}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(data, f)
    _fsync_dir(path.parent)
    return path


def link_checkpoint(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Make ``dst`` hold the same bytes as the finished checkpoint ``src``, atomically: a hard
    link (no second write of a large file; safe because checkpoints are never modified in
    place, only replaced) or, where links are not supported, a copy; then rename onto ``dst``."""
    import shutil

    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.link")
    try:
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(dst.parent)
    return dst


_MINIZ = re.compile(r"failed reading zip archive: ([^.]*)")
_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def _read_error(path: Path, e: BaseException) -> str:
    """Why torch could not read ``path``, in our words (never torch's advice to retry with
    ``weights_only=False``)."""
    text = str(e)
    if "Weights only load failed" in text:
        g = _GLOBAL.search(text)
        what = f" (it names {g.group(1)})" if g else ""
        return (f"checkpoint {path} holds pickled objects other than tensors and plain values{what}; "
                "they are refused and never run. A forcediff checkpoint never holds them: the file is "
                "corrupt or not from forcediff")
    m = _MINIZ.search(text)
    if m:
        return f"checkpoint {path} is not a readable torch archive (truncated or corrupt: {m.group(1)})"
    if isinstance(e, EOFError):
        return f"checkpoint {path} is truncated (unexpected end of file)"
    detail = text.splitlines()[0][:200] if text else ""
    if "weights_only" in detail:
        detail = ""
    return (f"checkpoint {path} cannot be read (truncated or corrupt: {type(e).__name__}"
            + (f": {detail}" if detail else "") + ")")


def _check_types(path: Path, data: Mapping[str, Any]) -> None:
    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise CheckpointError(f"checkpoint {path}: key {key!r} must be {what}")

    need(isinstance(data["config_yaml"], str), "config_yaml", "a YAML string")
    mods = data["modalities"]
    need(isinstance(mods, dict) and set(mods) == {"wrench", "tactile"}
         and all(isinstance(v, bool) for v in mods.values()), "modalities",
         "{'wrench': bool, 'tactile': bool}")
    for key in ("model", "ema_model"):
        sd = data.get(key)
        if key == "ema_model" and sd is None:
            continue
        need(isinstance(sd, dict) and all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                          for k, v in sd.items()), key, "a state dict of tensors")


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)``, check its format and verify
    its ``integrity`` digest.

    Raises:
        CheckpointError: the file is missing, empty, truncated or corrupt, holds anything but
        tensors and plain values (e.g. pickled code, which is never run), its bytes differ
        from those written (digest mismatch), a required key is missing or of the wrong type,
        or it is not a forcediff checkpoint of a known version. The message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist" if not path.exists() else
                              f"checkpoint {path} is not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated zip, bad pickle, forbidden global, ...
        raise CheckpointError(_read_error(path, e)) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a forcediff checkpoint (no format={FORMAT!r})")
    version = data.get("format_version")
    if version != FORMAT_VERSION and version not in LEGACY_VERSIONS:
        raise CheckpointError(f"checkpoint {path} has format_version {version!r}; this forcediff "
                              f"reads versions {sorted({FORMAT_VERSION, *LEGACY_VERSIONS})}")
    if version == FORMAT_VERSION:
        stored = data.get(INTEGRITY_KEY)
        if not (isinstance(stored, dict) and stored.get("algorithm") == DIGEST_ALGORITHM
                and isinstance(stored.get("digest"), str)):
            raise CheckpointError(f"checkpoint {path} has no valid {INTEGRITY_KEY!r} digest")
        got = payload_digest(data)
        if got != stored["digest"]:
            raise CheckpointError(f"checkpoint {path} is corrupt: its content digest {got[:16]}... differs "
                                  f"from the one stored when it was written ({stored['digest'][:16]}...)")
    else:
        warnings.warn(f"checkpoint {path} has format_version {version} (no integrity digest): "
                      "loaded unverified", stacklevel=2)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks keys {missing}")
    _check_types(path, data)
    return data


def same_payload(a: Any, b: Any) -> bool:
    """Whether two loaded payloads (checkpoints, state dicts, export configs) hold the same
    values, compared structurally (not through :func:`payload_digest`): tensors by dtype and
    value (``torch.equal``), dicts by keys, lists and tuples by type and items, other values by
    type and ``==`` (NaN equals NaN)."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_payload(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_payload(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and (a == b or a != a and b != b)


def content_id(data: Mapping[str, Any]) -> str:
    """An identifier of a loaded checkpoint's content: its stored digest (version 2) or the
    digest computed now (version 1). Equal ids = equal checkpoints, wherever the file lives."""
    stored = data.get(INTEGRITY_KEY)
    if isinstance(stored, dict) and isinstance(stored.get("digest"), str):
        return f"{DIGEST_ALGORITHM}:{stored['digest']}"
    return f"{DIGEST_ALGORITHM}:{payload_digest(data)}"


# ----------------------------------------------------------------------------- policy rebuild
def stored_config(data: Mapping[str, Any], path: str | os.PathLike = "checkpoint") -> dict[str, Any]:
    """The stored training config as plain containers, *unresolved*: it is untrusted input, so
    an interpolation stays a string (and is refused if it reaches a block that is built).

    Its cost is bounded before it is parsed (:mod:`forcediff.stored.limits`: size,
    nesting, values after alias expansion, number length).

    Raises:
        CheckpointError: ``config_yaml`` is not a YAML mapping or exceeds those limits, naming
        ``path``.
    """
    from omegaconf import OmegaConf

    from forcediff.stored.limits import StoredConfigError, check_yaml_cost

    try:
        check_yaml_cost(data["config_yaml"], f"checkpoint {path}: config_yaml")
        plain = OmegaConf.to_container(OmegaConf.create(data["config_yaml"]), resolve=False)
    except StoredConfigError as e:
        raise CheckpointError(str(e)) from None
    except Exception as e:  # noqa: BLE001 - YAML syntax, duplicate keys, ...
        first = str(e).splitlines()[0][:200] if str(e) else ""
        raise CheckpointError(f"checkpoint {path}: config_yaml is not valid YAML: "
                              f"{type(e).__name__}: {first}") from None
    if not isinstance(plain, dict):
        raise CheckpointError(f"checkpoint {path}: config_yaml is not a mapping")
    return plain


def build_policy(policy_cfg, modalities: Mapping[str, bool], source: str = "policy"):
    """Build the policy from its config block through the target registry
    (:func:`forcediff.model.export.policy_from_block`): the same path for a typed training
    config and for a block read from a checkpoint or export. A DiffusionPolicy is built from
    its :class:`~forcediff.model.policy_config.DiffusionPolicyConfig`.

    Args:
        policy_cfg: the ``policy`` node: a DictConfig (a composed training config; resolved
            here) or plain containers (read from a file; never resolved).
        modalities: the mask the policy is trained or stored with
            (:func:`forcediff.modalities.check_modalities`); a block's own ``modalities`` must
            equal it.
        source: names the block in errors (e.g. ``"runs/a/latest.pt: policy"``).

    Raises:
        TargetError: an unregistered ``_target_``, a Hydra special key, an interpolation in a
        plain block, or a value that is not plain data, naming the key.
        ValueError: a setting the policy's config refuses, naming ``policy.<key>``.
    """
    from omegaconf import DictConfig, OmegaConf

    from forcediff.model.export import policy_from_block

    if isinstance(policy_cfg, DictConfig):
        policy_cfg = OmegaConf.to_container(policy_cfg, resolve=True)
    return policy_from_block(policy_cfg, modalities, source)


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu", use_ema: bool = True,
                expect: type | None = None):
    """Rebuild a ready :class:`~forcediff.model.policy.DiffusionPolicy` from a ``.pt`` checkpoint.

    Args:
        path: a ``.pt`` file written by ``train.py`` (e.g. ``<run_dir>/checkpoints/latest.pt``).
        device: where the policy lives.
        use_ema: load the EMA weights (the default, as evaluation uses them) when present.
        expect: a class the stored policy must be (see
            :func:`forcediff.model.export.rebuild_policy`), or None.

    Returns:
        The policy in eval mode, normaliser and ``modalities`` restored from the checkpoint;
        its ``predict_action`` takes raw schema observations.

    Raises:
        CheckpointError: unreadable, corrupt or unsafe file, or a policy block that names an
        unregistered target or does not fit the stored weights; the message names ``path``.
    """
    from forcediff.model.export import rebuild_policy

    data = load_checkpoint(path)
    block = stored_config(data, path).get("policy")
    state = data["ema_model"] if use_ema and data.get("ema_model") is not None else data["model"]
    return rebuild_policy(block, data["modalities"], state, path, expect).to(device).eval()
