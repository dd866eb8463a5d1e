"""The policy's own file format: the pickle-free export, written and read below the policy.

``save_policy(policy, DIR)`` (or ``policy.save_pretrained(DIR)``) writes a folder in the
Hugging Face Hub layout::

    DIR/config.json         what to build: the policy block (``_target_`` and the policy's
                            config, for a DiffusionPolicy ``dataclasses.asdict`` of its
                            :class:`~forcediff.model.policy_config.DiffusionPolicyConfig`), its
                            modalities, the training task's env block, provenance (see below)
    DIR/model.safetensors   the weights (EMA when trained with EMA) and normaliser buffers

and :func:`load_exported_policy` (or ``DiffusionPolicy.from_pretrained(DIR)``) reads it back, as
LeRobot's ``PreTrainedPolicy`` owns ``save_pretrained`` / ``from_pretrained``. Nothing in it is
pickled: ``config.json`` is JSON, ``model.safetensors`` raw tensors with a JSON header, so
loading runs no code; the policy block is built through the target registry
(:mod:`forcediff.stored.targets`). The safetensors header metadata holds two SHA-256 digests,
of the exact ``config.json`` bytes and of the tensors (:func:`~forcediff.stored.integrity.payload_digest`
of the state dict), and both are checked on load: a changed byte in either file is a
:class:`CheckpointError`, never a silently different policy. Other files in ``DIR`` (a README,
a model card) are left alone.

``config.json`` keys: ``format`` (``"forcediff-policy"``), ``format_version``,
``forcediff_version``, ``torch_version``, ``policy`` (the ``_target_`` block), ``modalities``,
``env`` (the training task's env block or null), ``weights`` (``"ema"`` | ``"model"``),
``dtype`` (storage dtype of the parameters: ``"float32"``, ``"bfloat16"`` or ``"int8"``;
buffers such as the normaliser always stay float32), ``quantization`` (with ``"int8"`` only:
how the weights are stored, see below) and ``source`` (plain provenance, e.g. the checkpoint,
epoch and validation loss).

``dtype="int8"`` stores the weight of every Linear and Conv layer (U-Net and ResNets: nearly
all parameters) as symmetric int8 with one float32 scale per output channel
(:func:`forcediff.model.quant.quantize_module_weight`), the scale under the weight's key plus
:data:`SCALE_SUFFIX` in the same safetensors file; the other parameters (norms, biases) stay
float32. Loading dequantises (``q * scale``) into the float32 parameters; a policy built with
``inference_dtype="int8"`` also keeps the stored integers as its int8 inference weights.

A stored policy block of a class with a ``config_class`` (DiffusionPolicy's
:class:`~forcediff.model.policy_config.DiffusionPolicyConfig`) is read with its ``from_dict``
(keys an earlier forcediff did not write take their defaults) and built as ``cls(config)``;
other registered classes and factories are called with the block's keys.

``.pt`` training checkpoints (:mod:`forcediff.workspace.checkpoint`) stay for exact resume;
:mod:`forcediff.workspace.export` converts one into an export and loads either.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch

from forcediff.atomic import write_bytes_atomic
from forcediff.stored.integrity import CheckpointError, payload_digest
from forcediff.stored.limits import StoredConfigError, load_json_bounded
from forcediff.stored.targets import TARGET_KEY, TargetError, build_stored, resolve_target

EXPORT_FORMAT = "forcediff-policy"
EXPORT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STORAGE_DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "bfloat16": torch.bfloat16,
                                          "int8": torch.int8}
"""Allowed storage dtypes of an export's floating parameters (``int8``: Linear/Conv weights only,
with per-output-channel scales; the other parameters stay float32)."""
SCALE_SUFFIX = ".int8_scale"
"""Key suffix of an int8 weight's float32 scales (``<weight key><SCALE_SUFFIX>``)."""
INT8_METHOD = "symmetric int8, one float32 scale per output channel"
"""``config.json`` ``quantization.method`` of an int8 export."""


# ----------------------------------------------------------------------------- helpers
def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def target_name(policy: torch.nn.Module) -> str:
    """The registered ``_target_`` string that rebuilds ``policy``'s class.

    Raises:
        CheckpointError: the class is not registered (see ``forcediff.register_target``).
    """
    from forcediff.stored.targets import registered_targets

    cls = type(policy)
    name = f"{cls.__module__}.{cls.__qualname__}"
    for cand in [name, *registered_targets()]:
        try:
            if resolve_target(cand) is cls:
                return cand
        except TargetError:
            continue
    raise CheckpointError(f"save_policy: {name} is not a registered target, so the export could not be "
                          "loaded; register it first with forcediff.register_target")


def int8_weights(policy: torch.nn.Module) -> dict[str, torch.nn.Module]:
    """State-dict key -> layer of every weight ``dtype="int8"`` quantises (Linear and Conv)."""
    from forcediff.model.quant import quantizable

    return {f"{name}.weight" if name else "weight": m for name, m in policy.named_modules() if quantizable(m)}


def export_state(policy: torch.nn.Module, dtype: str = "float32") -> dict[str, torch.Tensor]:
    """``policy``'s state dict on the CPU, contiguous and unshared; floating *parameters* in
    ``dtype``, buffers (normaliser statistics, flags) as they are. With ``"int8"``, the
    Linear/Conv weights become int8 plus a ``<key>`` :data:`SCALE_SUFFIX` float32 scale tensor
    and the other floating parameters stay float32."""
    from forcediff.model.quant import quantize_module_weight

    if dtype not in STORAGE_DTYPES:
        raise ValueError(f"save_policy: dtype must be one of {list(STORAGE_DTYPES)}, got {dtype!r}")
    params = {k for k, _ in policy.named_parameters()}
    layers = int8_weights(policy) if dtype == "int8" else {}
    out = {}
    for k, v in policy.state_dict().items():
        t = v.detach().to("cpu")
        if k in layers:
            q, scale = quantize_module_weight(layers[k])
            out[k], out[k + SCALE_SUFFIX] = q.cpu().contiguous(), scale.cpu().contiguous()
            continue
        if k in params and t.is_floating_point() and dtype != "int8":
            t = t.to(STORAGE_DTYPES[dtype])
        out[k] = t.contiguous().clone()
    return out


def dequantized_state(path: Path, state: Mapping[str, torch.Tensor]) -> tuple[
        dict[str, torch.Tensor], dict[str, tuple[torch.Tensor, torch.Tensor]]]:
    """Split an int8 export's tensors into a loadable float32 state dict and the stored int8
    weights ``key -> (q, scale)``; every int8 tensor must have its scale and vice versa."""
    from forcediff.model.quant import dequantize_int8

    out, quantized = {}, {}
    for k, t in state.items():
        if k.endswith(SCALE_SUFFIX):
            base = k[:-len(SCALE_SUFFIX)]
            q = state.get(base)
            if q is None or q.dtype != torch.int8 or t.dtype != torch.float32 or t.ndim != q.ndim:
                raise _fail(path, f"{WEIGHTS_FILE}: scale {k!r} has no int8 weight {base!r} of its rank")
            quantized[base] = (q, t)
        elif t.dtype == torch.int8:
            if k + SCALE_SUFFIX not in state:
                raise _fail(path, f"{WEIGHTS_FILE}: int8 tensor {k!r} has no scale {k + SCALE_SUFFIX!r}")
        else:
            out[k] = t
    for k, (q, scale) in quantized.items():
        try:
            out[k] = dequantize_int8(q, scale)
        except RuntimeError:
            raise _fail(path, f"{WEIGHTS_FILE}: scale of {k!r} {tuple(scale.shape)} does not fit its "
                              f"weight {tuple(q.shape)}") from None
    return out, quantized


# ----------------------------------------------------------------------------- write
def save_policy(policy: torch.nn.Module, path: str | os.PathLike, dtype: str = "float32",
                env: Mapping[str, Any] | None = None, source: Mapping[str, Any] | None = None,
                weights: str = "ema") -> Path:
    """Export ``policy`` to the folder ``path`` (created; other files in it are kept).

    Args:
        policy: a policy with ``config`` (its constructor arguments as plain values) and
            ``modalities``, of a registered class (e.g. :class:`~forcediff.model.policy.DiffusionPolicy`);
            pass the EMA copy to export EMA weights.
        path: the export folder.
        dtype: storage dtype of the floating parameters, ``"float32"``, ``"bfloat16"`` (half
            the size; loading casts back to the policy's float32) or ``"int8"`` (Linear/Conv
            weights as per-output-channel int8, about a quarter of the size; loading
            dequantises; the other parameters in float32).
        env: the environment block to evaluate it in (the training task's ``env``), or None.
        source: plain provenance values (checkpoint path, epoch, val_loss, ...).
        weights: ``"ema"`` or ``"model"``, recorded in ``config.json``.

    Returns:
        ``path``. ``model.safetensors`` is written first and ``config.json`` last, each
        atomically: an interrupted export is refused on load (digest mismatch), never mixed.
    """
    from forcediff.version import __version__

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG_FILE, WEIGHTS_FILE):      # temp files of an interrupted export
        for stale in path.glob(f".{name}.*.tmp"):
            stale.unlink(missing_ok=True)
    fields = {k: v for k, v in policy_block(policy).items() if k != TARGET_KEY}
    block = {TARGET_KEY: target_name(policy), **fields}
    mods = {k: bool(v) for k, v in dict(policy.modalities).items()}
    config = {"format": EXPORT_FORMAT, "format_version": EXPORT_FORMAT_VERSION,
              "forcediff_version": __version__, "torch_version": str(torch.__version__),
              "policy": block, "modalities": mods, "env": None if env is None else dict(env),
              "weights": str(weights), "dtype": dtype, "source": dict(source or {})}
    if dtype == "int8":
        config["quantization"] = {"method": INT8_METHOD, "scale_suffix": SCALE_SUFFIX,
                                  "layers": len(int8_weights(policy)), "other_parameters": "float32"}
    return write_export(path, config, export_state(policy, dtype))


def write_export(path: str | os.PathLike, config: Mapping[str, Any],
                 state: Mapping[str, torch.Tensor]) -> Path:
    """Write ``config`` (plain JSON data) and ``state`` (CPU tensors) as the export folder
    ``path`` with fresh digests: the writing half of :func:`save_policy`, which builds both from
    a policy. ``model.safetensors`` is written first and ``config.json`` last, each atomically.

    The digests detect damage, not authorship: anyone can write a folder with valid digests,
    which is why loading builds only registered targets.
    """
    from safetensors.torch import save as st_save

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    try:
        config_bytes = (json.dumps(config, indent=2, allow_nan=False) + "\n").encode()
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"save_policy {path}: the config is not plain JSON data: {e}") from None
    meta = {"format": "pt", "forcediff_format": EXPORT_FORMAT,
            "format_version": str(EXPORT_FORMAT_VERSION),
            "config_sha256": _sha256(config_bytes), "tensors_sha256": payload_digest(state)}
    write_bytes_atomic(path / WEIGHTS_FILE, st_save(dict(state), metadata=meta))
    write_bytes_atomic(path / CONFIG_FILE, config_bytes)
    return path


# ----------------------------------------------------------------------------- read
@dataclass(frozen=True)
class Export:
    """A verified export: its parsed ``config.json``, tensors and content id."""

    path: Path
    config: dict[str, Any]
    state: dict[str, torch.Tensor]
    content_id: str


def _fail(path: Path, what: str) -> CheckpointError:
    return CheckpointError(f"exported policy {path}: {what}")


def read_export(path: str | os.PathLike) -> Export:
    """Read and verify an export folder (no code runs; nothing is unpickled).

    Raises:
        CheckpointError: naming the folder and file — a missing file, a header or JSON
        that does not parse or exceeds what a stored config may cost
        (:mod:`forcediff.stored.limits`), a digest that differs (changed or torn
        bytes, a hand-edited ``config.json``), an unknown format, or mistyped keys.
    """
    from safetensors.torch import load as st_load

    path = Path(path)
    if not path.is_dir():
        raise _fail(path, "is not a folder" if path.exists() else "does not exist")
    files = {}
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        f = path / name
        if not f.is_file():
            raise _fail(path, f"{name} is missing")
        files[name] = f.read_bytes()
    raw = files[WEIGHTS_FILE]
    meta = _safetensors_metadata(path, raw)
    if meta.get("forcediff_format") != EXPORT_FORMAT:
        raise _fail(path, f"{WEIGHTS_FILE} is not a forcediff export (no forcediff_format={EXPORT_FORMAT!r})")
    if meta.get("format_version") != str(EXPORT_FORMAT_VERSION):
        raise _fail(path, f"{WEIGHTS_FILE} has format_version {meta.get('format_version')!r}; this forcediff "
                          f"reads {EXPORT_FORMAT_VERSION}")
    if meta.get("config_sha256") != _sha256(files[CONFIG_FILE]):
        raise _fail(path, f"{CONFIG_FILE} differs from the one exported with {WEIGHTS_FILE} (sha256 "
                          "mismatch: edited, corrupt or from another export)")
    try:
        state = st_load(raw)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise _fail(path, f"{WEIGHTS_FILE} cannot be read (truncated or corrupt: {type(e).__name__}: "
                          f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
    digest = payload_digest(state)
    if meta.get("tensors_sha256") != digest:
        raise _fail(path, f"{WEIGHTS_FILE} is corrupt: its tensor digest differs from the one stored when "
                          "it was written")
    try:
        config = load_json_bounded(files[CONFIG_FILE], CONFIG_FILE)
    except StoredConfigError as e:
        raise _fail(path, str(e)) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _fail(path, f"{CONFIG_FILE} is not valid JSON: {e}") from None
    _check_config(path, config)
    return Export(path, config, state, f"sha256:{_sha256((meta['config_sha256'] + digest).encode())}")


def _safetensors_metadata(path: Path, raw: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file's header (8-byte little-endian length, JSON)."""
    if len(raw) < 8:
        raise _fail(path, f"{WEIGHTS_FILE} is truncated ({len(raw)} bytes)")
    n = int.from_bytes(raw[:8], "little")
    if n > len(raw) - 8:
        raise _fail(path, f"{WEIGHTS_FILE} is truncated or corrupt (a header of {n} bytes in a file of "
                          f"{len(raw)})")
    try:
        header = load_json_bounded(raw[8:8 + n], f"{WEIGHTS_FILE} header")
    except StoredConfigError as e:
        raise _fail(path, str(e)) from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise _fail(path, f"{WEIGHTS_FILE} has a corrupt header (not JSON)") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise _fail(path, f"{WEIGHTS_FILE} has no forcediff metadata in its header")
    return meta


def _check_config(path: Path, config: Any) -> None:
    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise _fail(path, f"{CONFIG_FILE} key {key!r} must be {what}")

    need(isinstance(config, dict), "(top level)", "a JSON object")
    need(config.get("format") == EXPORT_FORMAT, "format", repr(EXPORT_FORMAT))
    need(config.get("format_version") == EXPORT_FORMAT_VERSION, "format_version", str(EXPORT_FORMAT_VERSION))
    need(isinstance(config.get("policy"), dict), "policy", "a _target_ block")
    mods = config.get("modalities")
    need(isinstance(mods, dict) and set(mods) == {"wrench", "tactile"}
         and all(isinstance(v, bool) for v in mods.values()), "modalities",
         "{'wrench': bool, 'tactile': bool}")
    need(config.get("env") is None or isinstance(config.get("env"), dict), "env", "null or a _target_ block")
    need(config.get("dtype") in STORAGE_DTYPES, "dtype", f"one of {list(STORAGE_DTYPES)}")
    if config["dtype"] == "int8":
        quant = config.get("quantization")
        need(isinstance(quant, dict) and quant.get("method") == INT8_METHOD
             and quant.get("scale_suffix") == SCALE_SUFFIX, "quantization",
             f"{{'method': {INT8_METHOD!r}, 'scale_suffix': {SCALE_SUFFIX!r}, ...}} for dtype int8")


def load_exported_policy(path: str | os.PathLike, device: str | torch.device = "cpu",
                         expect: type | None = None):
    """Rebuild the policy of an export folder (verified by :func:`read_export`), in eval mode.
    Weights stored in bfloat16 are cast to the policy's own dtype by ``load_state_dict``; int8
    weights are dequantised, and kept as the int8 inference weights of layers that run
    ``inference_dtype="int8"``. ``expect``: a class the stored policy must be (checked before
    anything is built), or None."""
    from forcediff.model.unet import seed_int8_weights

    ex = read_export(path)
    state, quantized = ex.state, {}
    if ex.config["dtype"] == "int8":
        state, quantized = dequantized_state(ex.path, ex.state)
    if quantized and len(quantized) != ex.config["quantization"].get("layers"):
        raise _fail(ex.path, f"{WEIGHTS_FILE} holds {len(quantized)} int8 weights, {CONFIG_FILE} says "
                             f"{ex.config['quantization'].get('layers')}")
    policy = rebuild_policy(ex.config["policy"], ex.config["modalities"], state, ex.path, expect)
    policy = policy.to(device).eval()
    seed_int8_weights(policy, quantized)
    return policy


# ----------------------------------------------------------------------------- build
def policy_block(policy: torch.nn.Module) -> dict[str, Any]:
    """``policy.config`` as plain values: ``dataclasses.asdict`` of a config dataclass (a
    :class:`~forcediff.model.policy_config.DiffusionPolicyConfig`), a copy of a dict otherwise."""
    config = policy.config
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)


def policy_from_block(block: Any, modalities: Mapping[str, bool], source: str = "policy"):
    """Build a policy from its ``_target_`` block (plain values) through the target registry.

    A registered class with a ``config_class`` gets ``cls(config_class.from_dict(fields))``;
    any other registered class or factory is called with the block's keys
    (:func:`~forcediff.stored.targets.build_stored`).

    Args:
        block: the policy block (``_target_`` and the fields).
        modalities: the mask the policy is trained or stored with; the block's own
            ``modalities`` must equal it.
        source: names the block in errors (e.g. ``"runs/a/latest.pt: policy"``).

    Raises:
        TargetError: an unregistered ``_target_``, a Hydra special key, an interpolation, a
            value that is not plain data, or modalities that differ, naming the key.
        ValueError: a field the policy's config refuses (unknown, mistyped, impossible).
    """
    from forcediff.modalities import MASKABLE
    from forcediff.stored.targets import check_stored

    if not isinstance(block, Mapping):
        raise TargetError(source, f"expected a _target_ block, got {type(block).__name__}")
    cfg = dict(block)
    mask = {k: bool(modalities[k]) for k in MASKABLE}
    own = cfg.get("modalities")
    if own is not None and (not isinstance(own, Mapping) or dict(own) != mask):
        raise TargetError(f"{source}.modalities", f"{own} differs from the run's modalities {mask} "
                          "(the mask is set once, with +ablation=NAME)")
    if TARGET_KEY not in cfg:
        raise TargetError(source, f"expected a {TARGET_KEY} block, got {str(cfg)[:200]}")
    cls = resolve_target(cfg[TARGET_KEY], f"{source}.{TARGET_KEY}")
    config_class = getattr(cls, "config_class", None)
    if config_class is None:
        return build_stored(cfg, source)
    check_stored(cfg, source)                     # plain data only, before anything is parsed
    return cls(config_class.from_dict(cfg))


def rebuild_policy(block: Any, modalities: Mapping[str, bool], state: Mapping[str, torch.Tensor],
                   path: str | os.PathLike, expect: type | None = None):
    """Build a stored policy block and load ``state`` into it strictly; every failure is a
    :class:`CheckpointError` naming ``path`` (the checkpoint or export it came from).

    ``expect``: a class the policy must be (or derive from), checked on the registered
    ``_target_`` before anything is built; None accepts any registered policy."""
    if expect is not None and isinstance(block, Mapping):
        name = block.get(TARGET_KEY)
        try:
            built = resolve_target(name)
        except TargetError:
            built = None                    # build_policy below refuses it, naming the key
        if built is not None and not (isinstance(built, type) and issubclass(built, expect)):
            raise CheckpointError(f"checkpoint {path}: holds a {name!r}, not a "
                                  f"{expect.__module__}.{expect.__qualname__}")
    try:
        policy = policy_from_block(block, modalities, source=f"{path}: policy")
    except TargetError as e:
        raise CheckpointError(f"checkpoint {e}") from None
    except Exception as e:  # noqa: BLE001 - a stored argument the constructor rejects
        raise CheckpointError(f"checkpoint {path}: its policy block does not build: {type(e).__name__}: "
                              f"{str(e).splitlines()[0][:300] if str(e) else ''}") from None
    try:
        policy.load_state_dict(state, strict=True)
    except Exception as e:  # noqa: BLE001 - missing/unexpected keys, shape mismatch
        raise CheckpointError(f"checkpoint {path}: weights do not fit the policy its config builds: "
                              f"{str(e).splitlines()[0][:300]}") from None
    got = getattr(policy, "modalities", None)
    if got is not None and dict(got) != dict(modalities):
        raise CheckpointError(f"checkpoint {path}: policy modalities {dict(got)} != stored "
                              f"{dict(modalities)}")
    return policy


# ----------------------------------------------------------------------------- the policy's mixin
class HubPretrained:
    """``save_pretrained(dir)`` / ``cls.from_pretrained(dir)``: a folder in the Hugging Face Hub
    layout (``config.json`` + ``model.safetensors``), loadable by path with no network access
    and no ``huggingface_hub``. It is the export of :func:`save_policy` (same files, same
    digests), not a second format; a mixin of :class:`~forcediff.model.policy.DiffusionPolicy`."""

    def save_pretrained(self, save_directory: str | os.PathLike, dtype: str = "float32",
                        env: Mapping[str, Any] | None = None, source: Mapping[str, Any] | None = None,
                        weights: str = "ema") -> Path:
        """Write this policy to the folder ``save_directory`` (created; other files, e.g. a
        ``README.md`` model card, are kept) and return its path.

        Args:
            dtype: storage dtype of the floating parameters, ``"float32"``, ``"bfloat16"``
                (half the size) or ``"int8"`` (Linear/Conv weights as per-output-channel int8,
                a quarter; the other parameters float32); buffers such as the normaliser stay
                float32.
            env: the environment block to evaluate it in (``eval.py`` reads it), or None.
            source: plain provenance values recorded in ``config.json``.
            weights: ``"ema"`` or ``"model"``: which weights these are, recorded in ``config.json``.
        """
        return save_policy(self, save_directory, dtype=dtype, env=env, source=source, weights=weights)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | os.PathLike,
                        device: str | torch.device = "cpu"):
        """The policy saved in the local folder ``pretrained_name_or_path``, in eval mode on
        ``device``.

        Both files are verified against the digests written with them, and the policy block
        may only name a registered ``_target_`` that is ``cls`` or a subclass (checked before
        anything is built; see :mod:`forcediff.stored.targets`).

        Raises:
            NotADirectoryError: not a local folder (a Hub repo id must be downloaded first,
                e.g. with ``huggingface_hub.snapshot_download``).
            CheckpointError: a missing, changed or corrupt file, an unregistered target or
                another class than ``cls``; the message names the folder.
        """
        path = Path(pretrained_name_or_path)
        if not path.is_dir():
            raise NotADirectoryError(
                f"from_pretrained: {str(pretrained_name_or_path)!r} is not a local folder; forcediff "
                "loads by path only (download a Hub repo first, e.g. huggingface_hub.snapshot_download)")
        return load_exported_policy(path, device=device, expect=cls)
