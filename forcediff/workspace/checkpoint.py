"""Training checkpoints: tensors and plain values only, written atomically, loaded safely.

Format (DESIGN.md §2 "Checkpoints"), one ``torch.save`` dict, readable with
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
=====================  ============================================================

Objects are rebuilt from ``config_yaml`` with Hydra's ``instantiate``; only ``_target_``s
inside the ``forcediff`` package are accepted (:func:`forcediff.workspace.config.check_targets`).
"""

from __future__ import annotations

import os
import random
import tempfile
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

FORMAT = "forcediff-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "config_yaml", "modalities", "model", "shapes")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupt, unsafe or of another format."""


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


def save_checkpoint(payload: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` to ``path`` atomically: temp file in the same directory, fsync, rename.

    A crash at any point leaves either the previous file or the new one, never a torn file.
    The format and version keys are added here; the payload is checked with
    :func:`check_plain` first.
    """
    check_plain(dict(payload))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, **payload}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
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


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` and check its format.

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, holds anything but tensors
        and plain values (e.g. pickled code, which is never run), or is not a forcediff
        checkpoint of a known version. The message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, bad pickle, forbidden global, ...
        raise CheckpointError(
            f"checkpoint {path} cannot be read safely (truncated, corrupt, or holding objects "
            f"other than tensors and plain values): {type(e).__name__}: {str(e).splitlines()[0][:300]}"
        ) from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a forcediff checkpoint (no format={FORMAT!r})")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format_version {version!r}; this forcediff "
                              f"reads version {FORMAT_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks keys {missing}")
    return data


# ----------------------------------------------------------------------------- policy rebuild
def config_from_checkpoint(data: Mapping[str, Any]):
    """The stored resolved training config as an OmegaConf DictConfig."""
    from omegaconf import OmegaConf

    return OmegaConf.create(data["config_yaml"])


def build_policy(policy_cfg, modalities: Mapping[str, bool]):
    """Instantiate the policy from its ``_target_`` block, refusing targets outside forcediff.

    Args:
        policy_cfg: the ``policy`` node of a training config (DictConfig or dict).
        modalities: ``{"wrench": bool, "tactile": bool}`` (overrides the block's own value).
    """
    from hydra.utils import instantiate
    from omegaconf import DictConfig, OmegaConf

    from forcediff.workspace.config import check_targets

    if not isinstance(policy_cfg, DictConfig):
        policy_cfg = OmegaConf.create(policy_cfg)
    check_targets(policy_cfg, "policy")
    cfg = OmegaConf.to_container(policy_cfg, resolve=True)
    if "modalities" in cfg:
        cfg["modalities"] = {"wrench": bool(modalities["wrench"]), "tactile": bool(modalities["tactile"])}
    return instantiate(cfg, _convert_="all")


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu", use_ema: bool = True):
    """Rebuild a ready :class:`~forcediff.model.policy.DiffusionPolicy` from a checkpoint.

    Args:
        path: a ``.pt`` file written by ``train.py`` (e.g. ``<run_dir>/checkpoints/latest.pt``).
        device: where the policy lives.
        use_ema: load the EMA weights (the default, as evaluation uses them) when present.

    Returns:
        The policy in eval mode, normaliser and ``modalities`` restored from the checkpoint;
        its ``predict_action`` takes raw schema observations.
    """
    data = load_checkpoint(path)
    cfg = config_from_checkpoint(data)
    policy = build_policy(cfg.policy, data["modalities"])
    state = data["ema_model"] if use_ema and data.get("ema_model") is not None else data["model"]
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the policy its config builds: "
                              f"{str(e).splitlines()[0][:300]}") from e
    got = getattr(policy, "modalities", None)
    if got is not None and dict(got) != dict(data["modalities"]):
        raise CheckpointError(f"checkpoint {path}: policy modalities {dict(got)} != stored "
                              f"{dict(data['modalities'])}")
    return policy.to(device).eval()
