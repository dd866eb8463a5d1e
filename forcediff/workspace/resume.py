"""What ``resume=true`` checks before it continues a run, and how it makes the run's files agree.

A resumed run continues ``checkpoints/latest.pt`` only when it would train the same thing:

* the composed config equals the one stored in the checkpoint, key by key, except the few
  settings in :data:`MAY_CHANGE_ON_RESUME` (when to stop, where and how fast to run, logging).
  A change of any other key (``training.lr``, ``seed``, ``data.batch_size``, ...) is refused
  with one line naming every differing key and both values; nothing is written first. A
  setting newer than the checkpoint (absent from its config) is accepted while it is off
  (``null``, ``false`` or empty), so a run resumes across a forcediff update that adds one. A
  change of an allowed key is logged and recorded (``progress.resumes`` in the checkpoint and
  ``resumes`` in ``summary.json``: the epoch it took effect and ``{key: [old, new]}``). The
  records a build writes into the stored config (:data:`BUILD_RECORDS`: which pretrained
  encoder weights the run started from) are not part of the composed config; they are compared
  once the policy is built (:func:`check_resumed_records`), so a resume refuses weight files
  whose content changed;
* the dataset has the same content: :func:`dataset_content_id` of the episodes it selects
  equals the id stored at the last save (``task.dataset_path`` may name another copy of the
  same buffer, never another buffer).

A kill during a save can leave ``best.pt`` or ``best/`` behind ``latest.pt`` (``latest`` is
written first); :func:`reconcile_best` re-links / re-exports them from the checkpoint the
latest progress names as the best, so that ``best``, ``latest`` and the summary agree again.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping

from forcediff.atomic import write_json_atomic as _write_json_atomic

MAY_CHANGE_ON_RESUME: tuple[str, ...] = (
    "resume", "run_dir", "task.dataset_path", "task.collect_workers",
    "training.num_epochs", "training.stop_after_epoch", "training.checkpoint_every",
    "training.device", "training.num_threads", "logging.", "distributed.timeout_s",
)
"""Config keys (a trailing ``.``: every key below) a resumed run may set differently from the
stored config. ``training.num_epochs`` changes where the cosine schedule ends (the steps taken
so far are unchanged); ``task.dataset_path`` may move, its content may not (checked by id)."""
BUILD_RECORDS: tuple[str, ...] = ("policy.camera_init", "policy.tactile_init")
"""Config blocks the training writes after building the policy (the pretrained encoders'
``{kind, path, digest}``), absent from a freshly composed config: a resume leaves them to
:func:`check_resumed_records`."""
DATASET_ID_KEYS: tuple[str, ...] = ("action", "tcp_pose", "wrench")
"""The per-step arrays hashed into :func:`dataset_content_id` (with every episode record): the
demonstrations' commands and proprioception identify a collection; hashing the camera frames
too would read the whole buffer a second time."""


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> ``{"a.b.c": leaf}`` (lists are leaves)."""
    if not isinstance(cfg, Mapping) or (not cfg and prefix):
        return {prefix.rstrip("."): cfg}
    out: dict[str, Any] = {}
    for k, v in cfg.items():
        out.update(flatten(v, f"{prefix}{k}."))
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal config values: bools only equal bools, numbers compare by value (NaN equals NaN)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (a != a and b != b)
    return a == b


def may_change(key: str) -> bool:
    """Whether ``key`` is one of :data:`MAY_CHANGE_ON_RESUME`."""
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in MAY_CHANGE_ON_RESUME)


def _build_record(key: str) -> bool:
    """Whether ``key`` lies in one of :data:`BUILD_RECORDS`."""
    return any(key == k or key.startswith(k + ".") for k in BUILD_RECORDS)


def _new_setting_off(stored: Any, now: Any) -> bool:
    """A setting the checkpoint predates (absent from its config) that is off now (``None``,
    ``False`` or empty): the run trains as it did, so a resume accepts it and records it."""
    return isinstance(stored, str) and stored == "(absent)" and (now is None or now is False
                                                                 or now == [] or now == {})


def config_changes(stored: Mapping[str, Any], now: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{key: (stored value, value now)}`` of every dotted key whose value differs (a key
    missing on one side is ``"(absent)"`` there)."""
    a, b = flatten(stored), flatten(now)
    out = {}
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, "(absent)"), b.get(k, "(absent)")
        if not _same(x, y):
            out[k] = (x, y)
    return out


def check_resumed_config(stored: Mapping[str, Any], now: Mapping[str, Any], source: str
                         ) -> dict[str, list]:
    """Refuse a resume whose config differs from the checkpoint's outside
    :data:`MAY_CHANGE_ON_RESUME`; return the allowed changes ``{key: [old, new]}``.

    Raises:
        ConfigError: one line naming every refused key with both values and ``source``.
    """
    from forcediff.workspace.config import ConfigError

    changes = {k: v for k, v in config_changes(stored, now).items() if not _build_record(k)}
    refused = {k: v for k, v in changes.items() if not (may_change(k) or _new_setting_off(*v))}
    if refused:
        shown = "; ".join(f"{k}: {short_value(a)} in the checkpoint, {short_value(b)} now"
                          for k, (a, b) in refused.items())
        allowed = ", ".join(k.rstrip(".") for k in MAY_CHANGE_ON_RESUME[2:])
        raise ConfigError(f"resume=true: this config differs from the run it continues ({source}): "
                          f"{shown}. A resumed run keeps its settings (only {allowed} may change); "
                          "start a new run_dir to train with other settings")
    return {k: [a, b] for k, (a, b) in changes.items() if k not in ("resume", "run_dir")}


def check_resumed_records(stored: Mapping[str, Any], now: Mapping[str, Any], source: str) -> None:
    """Refuse a resume whose policy, built again, records other pretrained encoder weights
    (:data:`BUILD_RECORDS`: another file or the same file with other content) than the stored
    config of ``source``; ``stored`` and ``now`` are whole configs (``now`` after the build
    wrote its records).

    Raises:
        ConfigError: one line naming each differing record with both values.
    """
    from forcediff.workspace.config import ConfigError

    differ = {k: v for k, v in config_changes(stored, now).items() if _build_record(k)}
    if differ:
        shown = "; ".join(f"{k}: {short_value(x)} in the checkpoint, {short_value(y)} now"
                          for k, (x, y) in differ.items())
        raise ConfigError(f"resume=true: the policy starts from other encoder weights than the run it "
                          f"continues ({source}): {shown}. Restore the weight files the run was "
                          "trained from, or start a new run_dir")


def short_value(v: Any) -> str:
    """``repr(v)``, cut to 60 characters: a config value as a refusal names it."""
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def dataset_content_id(buffer, episodes: list[int]) -> str:
    """``sha256:<hex>`` of the episodes a run trains and validates on: their records (seed,
    outcome, length, ...) and the bytes of their :data:`DATASET_ID_KEYS` arrays, in order.
    Equal ids = the same demonstrations, wherever the buffer lives."""
    import numpy as np

    h = hashlib.sha256()
    for i in episodes:
        h.update(json.dumps(buffer.episode_meta(i), sort_keys=True, default=str).encode())
        ep = buffer.get_episode(i, keys=DATASET_ID_KEYS)
        for k in DATASET_ID_KEYS:
            a = np.ascontiguousarray(ep[k])
            h.update(f"{k}{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
    return f"sha256:{h.hexdigest()}"


def check_resumed_dataset(stored: Mapping[str, Any] | None, content_id: str, path: Path,
                          source: str) -> bool:
    """Refuse a resume on other demonstrations than the checkpoint's (``stored``: its
    ``dataset`` entry). Returns False when the checkpoint predates content ids (not checked).

    Raises:
        ConfigError: naming both datasets and ``source``.
    """
    from forcediff.workspace.config import ConfigError

    stored = stored or {}
    old = stored.get("content_id")
    if old is None:
        return False
    if old != content_id:
        n_train, n_val = len(stored.get("train_episodes", [])), len(stored.get("val_episodes", []))
        raise ConfigError(f"resume=true: dataset {path} holds other demonstrations than the run was "
                          f"trained on ({stored.get('path')}, {n_train} train + {n_val} validation "
                          f"episodes; content id {old[:19]}... then, {content_id[:19]}... now; {source}); "
                          "resume with the same buffer or start a new run_dir")
    return True


def best_epoch(progress: Mapping[str, Any]) -> int | None:
    """The epoch whose validation loss is the progress' ``best_val_loss`` (the first, as
    training keeps a strictly lower loss only), or None when nothing was validated."""
    best = progress.get("best_val_loss")
    if not isinstance(best, float) or not math.isfinite(best):
        return None
    for h in progress.get("history") or []:
        if h.get("val_loss") == best:
            return int(h["epoch"])
    return None


def reconcile_best(ckpt_dir: Path, latest: Mapping[str, Any], best_name: str, export_name: str,
                   latest_name: str, export: Callable[[Path, Mapping[str, Any]], Any],
                   log: Callable[[str], None]) -> list[str]:
    """Make ``best.pt`` and the ``best/`` export agree with ``latest``'s progress after a kill
    during a save; returns what was repaired (empty when they already agreed).

    ``best.pt`` is re-linked to ``latest.pt`` when the latest epoch is the best one and
    ``best.pt`` is another file; ``best/`` is re-exported (``export(best_pt_path, payload)``)
    from ``best.pt`` when it is missing, unreadable (torn between its two files) or of another
    epoch. A ``best.pt`` of an epoch after ``latest`` (saved, then killed before ``latest``)
    is left: the resumed run trains that epoch again and rewrites it.
    """
    from forcediff.workspace.checkpoint import CheckpointError, content_id, link_checkpoint, load_checkpoint
    from forcediff.workspace.export import read_export

    want = best_epoch(latest["progress"])
    if want is None:
        return []
    done = []
    best_pt, latest_pt = ckpt_dir / best_name, ckpt_dir / latest_name
    if best_pt.exists() and os.path.samefile(best_pt, latest_pt):
        best = latest                   # a hard link of latest: the same bytes
    else:
        try:
            best = load_checkpoint(best_pt)
        except CheckpointError:
            best = None                 # missing, or torn by an older forcediff's non-atomic save
    if want == int(latest["progress"]["epoch"]) and (best is None or content_id(best) != content_id(latest)):
        link_checkpoint(latest_pt, best_pt)
        best = load_checkpoint(best_pt)
        done.append(f"{best_name} re-linked to {latest_name} (epoch {want}, the best)")
    if best is None:
        log(f"resume: {best_pt} cannot be read; it is written again when validation next improves")
        return done
    epoch = int(best["progress"]["epoch"])
    try:
        ex_epoch = read_export(ckpt_dir / export_name).config.get("source", {}).get("epoch")
    except CheckpointError:
        ex_epoch = None
    if ex_epoch != epoch:
        export(best_pt, best)
        done.append(f"{export_name}/ re-exported from {best_name} (epoch {epoch})")
    for d in done:
        log(f"resume: {d}: a save was interrupted")
    return done


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically (numpy scalars as floats)."""
    _write_json_atomic(path, data, default=float)
