"""The per-episode JSON record a replay buffer stores beside the data (``meta`` of ``add_episode``).

A record is a JSON object: string keys, JSON values (numpy scalars and arrays, enums, tuples are
converted). Every record of a buffer lives in one ``meta/zarr.json`` that is rewritten on each
append, so a record is also bounded: :data:`MAX_RECORD_DEPTH` levels of nesting and
:data:`MAX_RECORD_BYTES` of JSON.
"""

from __future__ import annotations

import json
from enum import Enum
from typing import Any, Mapping

import numpy as np

MAX_RECORD_DEPTH: int = 32
"""Most nested levels (objects and lists) of a record's values."""
MAX_RECORD_BYTES: int = 64 << 10
"""Largest JSON encoding of one record, bytes (64 KiB: a seed, outcome, agent and perturbation
take < 1 KiB; a per-step signal belongs in the data arrays)."""


class RecordError(ValueError):
    """A ``meta`` value cannot be stored as an episode record; the message names the entry."""


def _plain(name: str, value: Any, depth: int, seen: frozenset) -> Any:
    """``value`` as plain JSON data; raise :class:`RecordError` naming ``name`` otherwise."""
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, Enum):
        value = value.value  # Enum, e.g. safety.Outcome
    if isinstance(value, (Mapping, list, tuple)):
        if id(value) in seen:
            raise RecordError(f"episode meta '{name}' contains itself (a reference cycle)")
        if depth >= MAX_RECORD_DEPTH:
            short = name if len(name) <= 60 else name[:57] + "..."
            raise RecordError(f"episode meta '{short}' is nested deeper than {MAX_RECORD_DEPTH} levels")
        inner = seen | {id(value)}
        if isinstance(value, Mapping):
            for k in value:
                if not isinstance(k, str):
                    raise RecordError(f"episode meta '{name}' has the key {k!r} of type "
                                      f"{type(k).__name__}; record keys must be strings")
            return {k: _plain(f"{name}.{k}", v, depth + 1, inner) for k, v in value.items()}
        return [_plain(f"{name}[{i}]", v, depth + 1, inner) for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise RecordError(f"episode meta '{name}' is {value} (JSON has no NaN or inf)")
        return value
    raise RecordError(f"episode meta '{name}' is not JSON-serialisable: {type(value).__name__} "
                      f"{value!r:.80}")


def episode_record(meta: Mapping[str, Any] | None, length: int) -> dict:
    """The JSON record of an episode of ``length`` steps: ``meta``'s entries as plain JSON plus
    ``length``.

    Raises:
        RecordError: ``meta`` is not a mapping with string keys; a value is not JSON data
            (an object, NaN, a reference cycle, nested deeper than :data:`MAX_RECORD_DEPTH`);
            the record's JSON exceeds :data:`MAX_RECORD_BYTES`; ``meta["length"]`` disagrees
            with ``length``.
    """
    if meta is None:
        meta = {}
    if not isinstance(meta, Mapping):
        raise RecordError(f"episode meta must be a dict with string keys, got {type(meta).__name__}")
    for k in meta:
        if not isinstance(k, str):
            raise RecordError(f"episode meta has the key {k!r} of type {type(k).__name__}; "
                              f"record keys must be strings")
    record = {k: _plain(k, v, 1, frozenset({id(meta)})) for k, v in meta.items()}
    if "length" in record and (isinstance(record["length"], bool) or record["length"] != length):
        raise RecordError(f"episode meta length={record['length']!r} but arrays have {length} steps")
    record["length"] = int(length)
    size = len(json.dumps(record, allow_nan=False))
    if size > MAX_RECORD_BYTES:
        raise RecordError(f"episode meta is {size} bytes of JSON, more than {MAX_RECORD_BYTES} "
                          f"(store per-step signals as data, not meta)")
    return record
