"""The on-disk format of a replay buffer (:mod:`forcediff.data.replay_buffer`): its identity
and versions, chunking and codecs, writing an empty buffer, the records' hash, and the checks
of what may be opened or replaced."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from forcediff.data.buffer_locks import LOCK_FILES
from forcediff.schema import ALL_FIELDS

FORMAT_NAME = "forcediff.replay_buffer"
FORMAT_VERSION = 2
"""Written by :meth:`ReplayBuffer.create`: checksummed chunks, every chunk written."""
READABLE_VERSIONS = (1, 2)
"""1: no checksums, all-zero chunks not written (still opened and appended to)."""
CHECKED_VERSION = 2
"""First version whose chunks carry checksums and always exist."""
ENDS_KEY = "meta/episode_ends"
CHUNK_BYTES: int = 3 << 20
"""Target raw bytes per chunk (per key); the step count is rounded to a power of two."""
MAX_CHUNK_STEPS: int = 8192


class ReplayBufferError(ValueError):
    """The path is not a (readable) replay buffer, or a write request is invalid."""


def default_chunk_steps(key: str) -> int:
    """Steps per chunk for ``key``: largest power of two with ≤ CHUNK_BYTES raw, ≤ 8192."""
    f = ALL_FIELDS[key]
    step_bytes = int(np.prod(f.shape)) * f.dtype.itemsize
    return int(min(MAX_CHUNK_STEPS, 2 ** int(math.floor(math.log2(max(1, CHUNK_BYTES // step_bytes))))))


def chunk_codecs(key: str) -> tuple:
    """Blosc-lz4 (fast decode) for camera frames, Blosc-zstd level 3 for the other signals;
    then a CRC-32C checksum of the compressed chunk."""
    if ALL_FIELDS[key].dtype == np.uint8:
        return BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()
    return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"), Crc32cCodec()


WRITE_ALL_CHUNKS = {"write_empty_chunks": True}


def write_empty_buffer(path: Path, keys: tuple[str, ...], chunk_steps: Mapping[str, int]) -> None:
    """Write an empty version-:data:`FORMAT_VERSION` buffer into the (empty) directory ``path``;
    the root's identity last, so a killed create leaves no buffer that opens."""
    root = zarr.open_group(str(path), mode="a", zarr_format=3)
    data = root.create_group("data")
    meta = root.create_group("meta")
    for k in keys:
        f = ALL_FIELDS[k]
        c = int(chunk_steps.get(k, default_chunk_steps(k)))
        data.create_array(k, shape=(0, *f.shape), chunks=(c, *f.shape), dtype=f.dtype,
                          fill_value=0, compressors=chunk_codecs(k), config=WRITE_ALL_CHUNKS)
    meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype=np.int64, fill_value=0,
                      compressors=(Crc32cCodec(),), config=WRITE_ALL_CHUNKS)
    set_attributes(meta, {"episodes": [], "episodes_sha256": records_digest([])})
    set_attributes(root, {"format": FORMAT_NAME, "version": FORMAT_VERSION, "keys": list(keys)})


def set_attributes(node: zarr.Group, attrs: Mapping[str, Any]) -> None:
    """Set several attributes of ``node`` in one atomic ``zarr.json`` write.

    ``node.attrs.update(...)`` is not that: zarr's ``Attributes`` inherits
    ``MutableMapping.update``, which writes the file once per key, so a process killed between
    two keys leaves the first new value beside the second old one (records without their hash).
    """
    node.update_attributes(dict(attrs))


def records_digest(records: list) -> str:
    """SHA-256 of the episode records' canonical JSON (stored beside them, version 2)."""
    return hashlib.sha256(json.dumps(records, sort_keys=True, allow_nan=False).encode()).hexdigest()


def buffer_identity(path: Path, attrs: Mapping) -> tuple[int, tuple[str, ...]]:
    """The root attributes' (version, keys); raise naming what is not a readable buffer. The
    version is an ``int`` of :data:`READABLE_VERSIONS` (``True`` and ``2.0`` are not)."""
    if attrs.get("format") != FORMAT_NAME:
        raise ReplayBufferError(f"{path} is a zarr group but not a forcediff replay buffer "
                                f"(root attribute format={attrs.get('format')!r})")
    version = attrs.get("version")
    if type(version) is not int or version not in READABLE_VERSIONS:
        raise ReplayBufferError(f"{path}: replay buffer version {version!r} unsupported (this code "
                                f"reads the integers {list(READABLE_VERSIONS)})")
    keys = attrs.get("keys")
    if (not isinstance(keys, list) or not keys or any(not isinstance(k, str) or k not in ALL_FIELDS
                                                      for k in keys) or len(set(keys)) != len(keys)):
        raise ReplayBufferError(f"{path}: root attribute 'keys' must list distinct schema keys "
                                f"{list(ALL_FIELDS)}, got {keys!r}")
    return version, tuple(keys)


def check_replaceable(path: Path) -> None:
    """``create(overwrite=True)`` replaces only a replay buffer (or what a killed create left: a
    zarr group without attributes), never another directory's contents."""
    try:
        doc = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        doc = None
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    if not (isinstance(doc, dict) and doc.get("node_type") == "group" and isinstance(attrs, dict)
            and (not attrs or attrs.get("format") == FORMAT_NAME)):
        raise ReplayBufferError(f"{path} is not empty and not a forcediff replay buffer; "
                                f"overwrite=True replaces only a replay buffer (delete the "
                                f"directory yourself if you mean to)")


def clear_buffer_dir(path: Path) -> None:
    """Delete everything in ``path`` but its lock files (which stay held)."""
    for p in path.iterdir():
        if p.name in LOCK_FILES:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
