"""Episode replay buffer on a zarr v3 directory store, with atomic appends.

Layout (one zarr group per buffer)::

    <path>/                     root attrs: format, version, keys
      data/<key>                (n_steps_total, *field_shape) per schema key, concatenated over time
      meta/episode_ends         (n_episodes,) int64, exclusive end step of each episode
      meta  (group attrs)       "episodes": [ {per-episode record, JSON}, ... ],
                                "episodes_sha256": hash of the records (version 2)

A per-episode record holds what the caller passed as ``meta`` (scene ``seed``, ``outcome``,
``source`` sim/real, ``agent`` ...) plus ``length`` (steps), filled in by the buffer.

Atomic append
-------------
``add_episode`` writes, in this order: (1) every ``data/<key>`` (resize, then the slice),
(2) the episode record list and its hash in the ``meta`` attributes (one ``zarr.json``
write), (3) ``meta/episode_ends`` (resize, then the value) — the commit. An episode is
committed only when ``episode_ends[k]`` equals the cumulative sum of the records' lengths up
to ``k``; since the records are written after all data, a matching pair implies every byte
of the episode is on disk. Readers trust only the committed prefix; anything beyond (a torn
tail) is ignored, and opening with ``mode="a"`` truncates it away.

Why committed bytes cannot be torn: an episode usually starts inside a chunk that already
holds the end of the previous (committed) episode. zarr 3.1.6's ``LocalStore`` writes every
chunk (and every ``zarr.json``) to ``<name>.<uuid>.partial`` and then ``os.replace``-s it
over the old file, i.e. a chunk is rewritten as *read old, merge, write new file, rename*.
A process killed at any point leaves either the old chunk file (still holding the committed
bytes) or the new complete one (committed bytes copied unchanged), never a half-written
chunk; a stray ``*.partial`` file may remain and is deleted on the next ``mode="a"`` open.
``tests/test_data_replay_buffer.py`` checks this store behaviour (a rewritten chunk gets a
new inode) so a zarr upgrade that wrote in place would fail loudly. The guarantee covers
process death (SIGKILL, crash); surviving power loss would additionally need fsync, which
zarr does not do.

Writers and readers
-------------------
One writer at a time (``forcediff.data.buffer_locks``): ``open(path, "a")`` and ``create``
take the writer lock and hold it until :meth:`ReplayBuffer.close`; a closed buffer, and a
forked child's copy of a writer, refuse ``add_episode``. ``create(path, overwrite=True)``
takes the lock before deleting anything (refused while another writer appends), keeps the
lock files, and replaces only a replay buffer. A commit (the record and the end) is written
under an exclusive commit lock that readers share while they read the ends and the records
(in that order, the reverse of the writer's), then the data's lengths; so ``open(path, "r")``
reads one whole commit while another process appends. A reader that cannot take the lock
re-reads until two reads agree; only a state that stays the same is reported as damage.

An OS error while appending (``ENOSPC``, ``EROFS``) is one :class:`ReplayBufferError` that
says whether the committed episodes are intact, re-read from disk to check (a failed write
leaves a torn tail at most: zarr writes each file to a temp file first); the next
``add_episode`` of the same writer drops that tail and appends.

What an episode may hold: schema dtypes and shapes, and physically possible values
(:func:`forcediff.schema.episode_value_problem`: the sensor ranges the safety monitor uses for
faults, positions within 2 m, unit quaternions within ``QUAT_NORM_TOLERANCE``, suction in
[0, 1]); its record is a JSON object with string keys
(:func:`forcediff.data.episode_record.episode_record`).

Chunking: chunks span :data:`CHUNK_BYTES` of raw data per key (camera: 64 steps, 3 MiB raw;
tactile 2048 steps; low-dim signals 8192 steps), compressed with Blosc and byte shuffle —
lz4 for camera frames (faster to decode than zstd), zstd level 3
for the float signals — so a window read decodes one or two small chunks per key.

Integrity (format version 2)
----------------------------
Untrusted or damaged bytes never become data:

* every chunk carries a CRC-32C checksum (zarr v3's ``crc32c`` codec), so a flipped byte is
  a read error, not a wrong value;
* every chunk is written, even an all-zero one (``write_empty_chunks``), so a chunk file
  missing inside the committed steps is damage, never "zeros": reads check that the chunks
  they touch exist before decoding;
* every read error is a :class:`ReplayBufferError` naming the key, the chunk file and the
  buffer's path;
* opening checks the metadata: the committed prefix must be followed by at most one torn
  episode (data, then its record, then its end: the order ``add_episode`` writes them).
  Deleted, zeroed, non-monotone or over-long ``episode_ends``, records that disagree with
  them, or data shorter than the committed steps raise :class:`ReplayBufferError` in both
  modes; ``mode="a"`` truncates nothing but a torn tail.

Buffers of version 1 (written before checksums) still open and append (as version 1); for
them a missing chunk cannot be told from an all-zero one, so only the metadata checks and the
named read errors apply. The root ``version`` must be the integer 1 or 2 (``true`` and ``2.0``
are refused), a version-2 buffer must checksum every array, and a "version 1" that carries
checksums (a version edited back) is refused: a checksummed buffer is never read unchecked.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from forcediff.data.buffer_locks import LOCK_FILES, WriterLocks, os_reason, shared_commit_lock
from forcediff.data.episode_record import RecordError, episode_record
from forcediff.schema import ALL_FIELDS, SchemaError, episode_value_problem, validate_step_arrays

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
OPEN_RETRY_S: float = 10.0
"""How long a reader that could not take the commit lock keeps re-reading a changing buffer, s."""
OPEN_RETRY_PAUSE_S: float = 0.1
"""Pause between two such reads, s (longer than a commit's two metadata writes take)."""


class ReplayBufferError(ValueError):
    """The path is not a (readable) replay buffer, or a write request is invalid."""


def default_chunk_steps(key: str) -> int:
    """Steps per chunk for ``key``: largest power of two with ≤ CHUNK_BYTES raw, ≤ 8192."""
    f = ALL_FIELDS[key]
    step_bytes = int(np.prod(f.shape)) * f.dtype.itemsize
    return int(min(MAX_CHUNK_STEPS, 2 ** int(math.floor(math.log2(max(1, CHUNK_BYTES // step_bytes))))))


def _codecs(key: str) -> tuple:
    """Blosc-lz4 (fast decode) for camera frames, Blosc-zstd level 3 for the other signals;
    then a CRC-32C checksum of the compressed chunk."""
    if ALL_FIELDS[key].dtype == np.uint8:
        return BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()
    return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"), Crc32cCodec()


_WRITE_ALL_CHUNKS = {"write_empty_chunks": True}


def _write_empty(path: Path, keys: tuple[str, ...], chunk_steps: Mapping[str, int]) -> None:
    """Write an empty version-:data:`FORMAT_VERSION` buffer into the (empty) directory ``path``;
    the root's identity last, so a killed create leaves no buffer that opens."""
    root = zarr.open_group(str(path), mode="a", zarr_format=3)
    data = root.create_group("data")
    meta = root.create_group("meta")
    for k in keys:
        f = ALL_FIELDS[k]
        c = int(chunk_steps.get(k, default_chunk_steps(k)))
        data.create_array(k, shape=(0, *f.shape), chunks=(c, *f.shape), dtype=f.dtype,
                          fill_value=0, compressors=_codecs(k), config=_WRITE_ALL_CHUNKS)
    meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype=np.int64, fill_value=0,
                      compressors=(Crc32cCodec(),), config=_WRITE_ALL_CHUNKS)
    _set_attributes(meta, {"episodes": [], "episodes_sha256": records_digest([])})
    _set_attributes(root, {"format": FORMAT_NAME, "version": FORMAT_VERSION, "keys": list(keys)})


def _set_attributes(node: zarr.Group, attrs: Mapping[str, Any]) -> None:
    """Set several attributes of ``node`` in one atomic ``zarr.json`` write.

    ``node.attrs.update(...)`` is not that: zarr's ``Attributes`` inherits
    ``MutableMapping.update``, which writes the file once per key, so a process killed between
    two keys leaves the first new value beside the second old one (records without their hash).
    """
    node.update_attributes(dict(attrs))


def records_digest(records: list) -> str:
    """SHA-256 of the episode records' canonical JSON (stored beside them, version 2)."""
    return hashlib.sha256(json.dumps(records, sort_keys=True, allow_nan=False).encode()).hexdigest()


class CheckedArray:
    """Read access to one on-disk array of a buffer that turns damage into named errors.

    ``a[start:stop]`` and ``a.get_orthogonal_selection((steps,))`` read along the time axis
    like the zarr array; before decoding, the chunk files they touch must exist (format
    version 2), and any failure (missing chunk, checksum mismatch, undecodable bytes) raises
    :class:`ReplayBufferError` naming the key, the chunk file and the buffer. Every other
    attribute (``shape``, ``dtype``, ``chunks``, ``compressors``, ...) is the zarr array's.
    """

    def __init__(self, buffer_path: Path, key: str, array: zarr.Array, check_presence: bool):
        self._path = Path(buffer_path)
        self.key = key
        self.raw = array
        self._check_presence = check_presence
        self._dir = self._path / (key if key == ENDS_KEY else f"data/{key}")

    def __getattr__(self, name):
        if name.startswith("__") or name == "raw":  # not yet set (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.raw, name)

    def __len__(self) -> int:
        return int(self.raw.shape[0])

    def chunk_file(self, i: int) -> Path:
        """File of chunk ``i`` along the time axis."""
        idx = (int(i),) + (0,) * (self.raw.ndim - 1)
        return self._dir / self.raw.metadata.encode_chunk_key(idx)

    def _fail(self, chunk: int, what: str, cause: BaseException | None = None):
        raise ReplayBufferError(f"{self._path}: cannot read '{self.key}' chunk {chunk} "
                                f"({self.chunk_file(chunk)}): {what}") from cause

    def _read(self, chunk_ids: np.ndarray, read):
        if self._check_presence:
            for c in chunk_ids:
                if not self.chunk_file(c).is_file():
                    self._fail(int(c), "chunk file missing (damaged buffer)")
        try:
            return read()
        except Exception as e:  # noqa: BLE001 - zarr/numcodecs raise many types; find the chunk
            step = self.raw.chunks[0]
            for c in chunk_ids:
                try:
                    self.raw[int(c) * step:min((int(c) + 1) * step, self.raw.shape[0])]
                except Exception as e_chunk:  # noqa: BLE001
                    self._fail(int(c), f"{type(e_chunk).__name__}: {e_chunk}", e_chunk)
            raise ReplayBufferError(f"{self._path}: cannot read '{self.key}': "
                                    f"{type(e).__name__}: {e}") from e

    def __getitem__(self, sel):
        if not isinstance(sel, slice) or sel.step not in (None, 1):
            raise TypeError(f"'{self.key}': read contiguous steps a[start:stop] "
                            f"(or get_orthogonal_selection), got {sel!r}")
        start, stop, _ = sel.indices(len(self))
        c = self.raw.chunks[0]
        ids = np.arange(start // c, -(-stop // c)) if stop > start else np.zeros(0, np.int64)
        return self._read(ids, lambda: self.raw[start:stop])

    def get_orthogonal_selection(self, selection):
        """``selection = (steps,)``: (n,) int steps, read in one call (each chunk once)."""
        steps = np.asarray(selection[0], dtype=np.int64)
        ids = np.unique(steps // self.raw.chunks[0])
        return self._read(ids, lambda: self.raw.get_orthogonal_selection(selection))


class _Inconsistent(ReplayBufferError):
    """The metadata read disagree (damage, or a commit read half-way without the lock)."""


@dataclass
class _State:
    """One read of a buffer's commit state: the ends first, then the records, then the data's
    lengths (the reverse of the order ``add_episode`` writes them, so each later read is at
    least as new as the earlier ones)."""

    ends_array: zarr.Array
    ends: np.ndarray
    meta: zarr.Group
    meta_attrs: dict
    data: dict[str, zarr.Array]
    locked: bool = False
    """Read while holding the shared commit lock (no half commit can be in it)."""

    @property
    def signature(self) -> tuple:
        """What changes when a writer appends: compared by a reader that retries."""
        records = self.meta_attrs.get("episodes")
        return (tuple(self.ends.tolist()), len(records) if isinstance(records, list) else -1,
                self.meta_attrs.get("episodes_sha256"),
                tuple(int(a.shape[0]) for a in self.data.values()))


def _identity(path: Path, attrs: Mapping) -> tuple[int, tuple[str, ...]]:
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


def _open_root(path: Path, mode: str) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode="r" if mode == "r" else "r+", zarr_format=3)
    except Exception as e:  # zarr raises several types for a non-group path
        raise ReplayBufferError(f"{path} is not a zarr v3 group (not a replay buffer): {e}") from e


def _node(path: Path, root: zarr.Group, name: str) -> zarr.Array:
    """The array ``name`` (``data/<key>`` or :data:`ENDS_KEY`), its metadata read now; checked
    against the schema's dtype and shape."""
    try:
        node = root[name]
    except Exception as e:  # noqa: BLE001 - missing or unreadable zarr.json
        raise ReplayBufferError(f"{path}: replay buffer is missing array '{name}' "
                                f"(or its zarr.json is unreadable: {e})") from e
    field = ALL_FIELDS[name.removeprefix("data/")] if name != ENDS_KEY else None
    want = (np.dtype(np.int64), 1) if field is None else (field.dtype, 1 + len(field.shape))
    if (not isinstance(node, zarr.Array) or node.dtype != want[0] or node.ndim != want[1]
            or (field is not None and tuple(node.shape[1:]) != field.shape)):
        raise ReplayBufferError(f"{path}: array '{name}' has the wrong type, dtype or shape "
                                f"({getattr(node, 'dtype', '?')} {getattr(node, 'shape', '?')})")
    return node


def _read_state(path: Path, root: zarr.Group, keys: tuple[str, ...], shared_lock: bool) -> _State:
    """Read the commit state now: ``meta/episode_ends`` (metadata and values), then the records
    (``meta/zarr.json``) — both under the shared commit lock when ``shared_lock`` — then the
    data arrays' metadata (the data only grows, so its lengths read after the records cover them)."""
    with (shared_commit_lock(path) if shared_lock else contextlib.nullcontext(True)) as locked:
        ends_array, ends, meta, meta_attrs = _read_commit(path, root)
    data = {k: _node(path, root, f"data/{k}") for k in keys}
    return _State(ends_array, ends, meta, meta_attrs, data, locked)


def _read_commit(path: Path, root: zarr.Group) -> tuple:
    """``meta/episode_ends`` (array, values), then the meta group and its attributes."""
    ends_array = _node(path, root, ENDS_KEY)
    try:
        ends = np.asarray(ends_array[:], dtype=np.int64)
    except Exception as e:  # noqa: BLE001 - name the damaged chunk
        CheckedArray(path, ENDS_KEY, ends_array, False)[0:ends_array.shape[0]]
        raise ReplayBufferError(f"{path}: cannot read '{ENDS_KEY}': {e}") from e
    try:
        meta = root["meta"]
        meta_attrs = dict(meta.attrs)
    except Exception as e:  # noqa: BLE001 - missing or unreadable meta/zarr.json
        raise ReplayBufferError(f"{path}: replay buffer group 'meta' is missing or its "
                                f"zarr.json is unreadable: {e}") from e
    if not isinstance(meta, zarr.Group):
        raise ReplayBufferError(f"{path}: 'meta' is not a zarr group")
    return ends_array, ends, meta, meta_attrs


def _has_checksum(a: zarr.Array) -> bool:
    return any(isinstance(c, Crc32cCodec) for c in a.metadata.codecs)


def _check_checksums(path: Path, version: int, state: _State) -> None:
    """A version-2 buffer must checksum every array; a version-1 buffer must carry no checksum
    (a version edited back to 1 would otherwise read a checksummed buffer without its checks)."""
    arrays = {ENDS_KEY: state.ends_array, **{f"data/{k}": a for k, a in state.data.items()}}
    if version >= CHECKED_VERSION:
        missing = [n for n, a in arrays.items() if not _has_checksum(a)]
        if missing:
            raise ReplayBufferError(f"{path}: version-{version} buffer whose arrays {missing} carry "
                                    f"no CRC-32C checksum codec (edited zarr.json?); refused")
    else:
        marks = [n for n, a in arrays.items() if _has_checksum(a)]
        marks += ["meta: episodes_sha256"] if "episodes_sha256" in state.meta_attrs else []
        if marks:
            raise ReplayBufferError(f"{path}: root attribute version is 1 but the buffer carries "
                                    f"version-{CHECKED_VERSION} checksums ({', '.join(marks)}): the "
                                    f"version was edited; refused (it would be read unchecked)")


def _check_replaceable(path: Path) -> None:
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


def _clear(path: Path) -> None:
    """Delete everything in ``path`` but its lock files (which stay held)."""
    for p in path.iterdir():
        if p.name in LOCK_FILES:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


class ReplayBuffer:
    """Episodes of schema arrays in a zarr v3 group. Use :meth:`create` or :meth:`open`.

    Attributes:
        path: the directory.
        keys: the data keys every episode holds (subset of :data:`forcediff.schema.ALL_FIELDS`).
        mode: 'r' (read only) or 'a' (append; one writer at a time, held by a file lock until
            :meth:`close`, after which the buffer refuses writes).
    """

    def __init__(self, path: Path, mode: str, version: int, keys: tuple[str, ...],
                 state: _State, locks: WriterLocks | None):
        self.path = Path(path)
        self.mode = mode
        self.version = version
        self.keys: tuple[str, ...] = keys
        self._locks = locks
        self._needs_repair = False
        self._attach(state)

    def _attach(self, state: _State) -> None:
        """Use the arrays of ``state`` and find its committed prefix."""
        checked = self.version >= CHECKED_VERSION

        def array(a: zarr.Array) -> zarr.Array:
            return a.with_config(_WRITE_ALL_CHUNKS) if self.mode == "a" and checked else a

        self._data = {k: CheckedArray(self.path, k, array(a), checked) for k, a in state.data.items()}
        self._meta = state.meta
        self._ends_arr = CheckedArray(self.path, ENDS_KEY, array(state.ends_array), checked)
        self._load_committed(state)

    # ------------------------------------------------------------------ open/create
    @classmethod
    def create(cls, path, keys: Iterable[str] | None = None,
               chunk_steps: Mapping[str, int] | None = None, overwrite: bool = False) -> "ReplayBuffer":
        """Create an empty buffer at ``path`` (a directory) and open it for appending.

        Args:
            keys: data keys (default: every key of the schema, observations and action).
            chunk_steps: optional per-key override of steps per chunk.
            overwrite: replace an existing replay buffer (never another directory's contents);
                refused while another writer has it open. Otherwise a non-empty path is an error.
        """
        path = Path(path)
        keys = tuple(ALL_FIELDS) if keys is None else tuple(keys)
        unknown = [k for k in keys if k not in ALL_FIELDS]
        if unknown:
            raise ReplayBufferError(f"unknown key(s) {unknown}; schema keys are {list(ALL_FIELDS)}")
        if path.exists() and not path.is_dir():
            raise ReplayBufferError(f"{path} is a file, not a directory for a replay buffer")

        def check_content() -> bool:  # before taking the lock too: no lock file left in a refusal
            if not (path.is_dir() and any(p.name not in LOCK_FILES for p in path.iterdir())):
                return False
            if not overwrite:
                raise ReplayBufferError(f"{path} already exists and is not empty (pass overwrite=True)")
            _check_replaceable(path)
            return True

        check_content()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ReplayBufferError(f"{path}: cannot create the buffer: {os_reason(e)}") from e
        locks = WriterLocks(path, ReplayBufferError)
        try:
            with locks.commit():
                if check_content():
                    _clear(path)
                _write_empty(path, keys, chunk_steps or {})
            return cls._load(path, "a", locks)
        except OSError as e:
            locks.release()
            raise ReplayBufferError(f"{path}: cannot create the buffer: {os_reason(e)}") from e
        except BaseException:
            locks.release()
            raise

    @classmethod
    def open(cls, path, mode: str = "r") -> "ReplayBuffer":
        """Open an existing buffer. ``mode="a"`` locks it for this writer and truncates any
        uncommitted tail left by a killed writer; ``mode="r"`` changes nothing on disk and reads
        one consistent commit, even while a writer appends."""
        path = Path(path)
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        if not path.is_dir():
            raise ReplayBufferError(f"{path}: no such directory (not a replay buffer)")
        locks = WriterLocks(path, ReplayBufferError) if mode == "a" else None
        try:
            buf = cls._load(path, mode, locks)
            if mode == "a":
                with locks.commit():
                    buf._truncate_tail()
            return buf
        except BaseException as e:
            if locks is not None:
                locks.release()
            if isinstance(e, OSError):
                raise ReplayBufferError(f"{path}: cannot open ({mode!r}): {os_reason(e)}") from e
            raise

    @classmethod
    def _load(cls, path: Path, mode: str, locks: WriterLocks | None) -> "ReplayBuffer":
        """Read the metadata and build the buffer. A reader holds the shared commit lock while it
        reads; one that cannot re-reads until two reads :data:`OPEN_RETRY_PAUSE_S` apart agree,
        so a commit in flight is never reported as damage (for :data:`OPEN_RETRY_S` at most)."""
        root = _open_root(path, mode)
        version, keys = _identity(path, dict(root.attrs))
        deadline, previous = time.monotonic() + OPEN_RETRY_S, None
        while True:
            # with the writer lock held (mode 'a') nothing else writes: no commit lock needed
            state = _read_state(path, root, keys, shared_lock=mode == "r")
            _check_checksums(path, version, state)
            try:
                return cls(path, mode, version, keys, state, locks)
            except _Inconsistent:
                if state.locked or state.signature == previous:
                    raise
                if time.monotonic() > deadline:
                    raise ReplayBufferError(
                        f"{path}: the buffer's metadata changed on every read for {OPEN_RETRY_S:g} s "
                        f"(a writer appending without the commit lock?); not damage, try again") from None
            previous = state.signature
            time.sleep(OPEN_RETRY_PAUSE_S)

    def close(self) -> None:
        """Release the writer lock (if any); the buffer then refuses writes."""
        if self._locks is not None:
            self._locks.release()
            self._locks = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ commit logic
    def _inconsistent(self, what: str) -> ReplayBufferError:
        return _Inconsistent(f"{self.path}: inconsistent replay buffer metadata ({what}); "
                             f"nothing was changed. Only a torn last episode is ever dropped: "
                             f"restore '{ENDS_KEY}' and meta/zarr.json from a copy")

    def _load_committed(self, state: _State) -> None:
        """Find the committed prefix and check that everything beyond it is a torn tail.

        Committed: episode k whose ``episode_ends[k]`` equals the cumulative sum of the records'
        lengths (all > 0) and lies within every data array. ``add_episode`` writes data, then
        the record, then the end, so a killed writer leaves at most one record and one end
        beyond the committed prefix (an end only after its record, and still holding the fill
        value 0 while unwritten), and data arrays at least
        as long as the committed steps (the new record's steps too once it is written). Any
        other state is damage and raises :class:`ReplayBufferError`, whatever the mode.
        """
        attrs = state.meta_attrs
        records = attrs.get("episodes", None)
        if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
            raise self._inconsistent("meta attribute 'episodes' is missing or not a list of records")
        if self.version >= CHECKED_VERSION and attrs.get("episodes_sha256") != records_digest(records):
            raise self._inconsistent("the episode records in meta/zarr.json do not match their "
                                     "stored hash 'episodes_sha256' (edited or damaged)")
        lengths = []
        for i, r in enumerate(records):
            v = r.get("length")
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise self._inconsistent(f"episode {i} record has length {v!r}; must be an int >= 1")
            lengths.append(v)
        ends = state.ends
        cum = np.cumsum(np.asarray(lengths, dtype=np.int64))
        data_len = {k: int(a.shape[0]) for k, a in state.data.items()}
        shortest = min(data_len.values())
        m = min(len(records), len(ends))
        ok = (ends[:m] == cum[:m]) & (ends[:m] <= shortest)
        n = int(np.argmin(ok)) if not ok.all() else m
        if n:  # the committed ends must be real, checksummed bytes
            self._ends_arr[0:n]
        steps = int(cum[n - 1]) if n else 0
        extra_records, extra_ends = len(records) - n, len(ends) - n
        torn_end_ok = extra_ends == 0 or int(ends[n]) == 0  # resized, value not yet written
        if (extra_records not in (0, 1) or extra_ends not in (0, 1) or extra_ends > extra_records
                or not torn_end_ok):
            where = (f"episode_ends[{n}] = {int(ends[n])}, records say {int(cum[n])}"
                     if n < m else f"{len(records)} records, {len(ends)} episode_ends")
            raise self._inconsistent(f"{n} episodes agree, then {extra_records} more record(s) and "
                                     f"{extra_ends} more end(s): {where}")
        need = steps + (lengths[n] if extra_records else 0)
        short = {k: v for k, v in data_len.items() if v < need}
        if short:
            raise self._inconsistent(f"data arrays {short} are shorter than the {need} steps "
                                     f"the records describe")
        self._records = records[:n]
        self._ends = ends[:n].copy()
        self._ends.setflags(write=False)
        self._torn = (extra_records or extra_ends or any(v != steps for v in data_len.values()))

    def _truncate_tail(self) -> None:
        """Drop everything a killed writer left beyond the committed prefix (mode 'a'; under the
        commit lock)."""
        for p in self.path.rglob("*.partial"):
            p.unlink(missing_ok=True)
        if not self._torn:
            return
        n, steps = self.n_episodes, self.n_steps
        if self._ends_arr.shape[0] != n:
            self._ends_arr.raw.resize((n,))
        if len(self._meta.attrs.get("episodes", [])) != n:
            self._write_records(self._records)
        for a in self._data.values():
            if a.shape[0] != steps:
                a.raw.resize((steps, *a.shape[1:]))
        self._torn = False

    # ------------------------------------------------------------------ writing
    def _write_records(self, records: list) -> None:
        """Replace the record list (one atomic zarr.json write, with its hash in version 2)."""
        attrs = {"episodes": records}
        if self.version >= CHECKED_VERSION:
            attrs["episodes_sha256"] = records_digest(records)
        _set_attributes(self._meta, attrs)

    def _check_writable(self) -> None:
        if self.mode != "a":
            raise ReplayBufferError(f"{self.path} is open read-only; open(path, mode='a') to append")
        if self._locks is None:
            raise ReplayBufferError(f"{self.path}: this ReplayBuffer was closed (its writer lock "
                                    f"released); ReplayBuffer.open(path, mode='a') to append again")
        if not self._locks.held:
            raise ReplayBufferError(f"{self.path}: this ReplayBuffer does not hold the writer "
                                    f"lock (opened for appending by process {self._locks.pid}; "
                                    f"this is process {os.getpid()}: a fork or a pickled copy); "
                                    f"open it here with ReplayBuffer.open(path, mode='a')")

    def add_episode(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None) -> int:
        """Append one episode atomically; returns its index.

        Args:
            arrays: key -> (T, *field_shape) array for every key of the buffer, schema dtypes,
                T ≥ 1 equal across keys, values physically possible
                (:func:`forcediff.schema.episode_value_problem`: the sensor ranges the safety
                monitor uses, TCP positions within 2 m, unit quaternions within
                :data:`~forcediff.schema.QUAT_NORM_TOLERANCE`, suction commands in [0, 1]).
            meta: per-episode record: string keys, JSON values (seed, outcome, source, agent, ...;
                see :func:`forcediff.data.episode_record.episode_record`).
        Raises:
            SchemaError: missing/unexpected key, wrong dtype/shape, length mismatch, NaN/inf, an
                impossible value (naming the key, the step and the value).
            ReplayBufferError: read-only or closed buffer, invalid meta, empty episode; an OS
                error while writing (disk full, read-only file system): the episode is then not
                committed and the committed ones are intact, as the message says.
        """
        self._check_writable()
        extra = [k for k in arrays if k not in self.keys]
        if extra:
            raise SchemaError(f"unexpected key(s) {extra}; this buffer holds {list(self.keys)}")
        T = validate_step_arrays(arrays, keys=self.keys, leading=1, check_finite=True)
        if T < 1:
            raise ReplayBufferError("episode has no steps")
        for k in self.keys:
            problem = episode_value_problem(k, arrays[k])
            if problem:
                raise SchemaError(f"add_episode: {problem}; episode not written")
        try:
            record = episode_record(meta, T)
        except RecordError as e:
            raise ReplayBufferError(str(e)) from None
        n = self.n_episodes
        try:
            if self._needs_repair:
                self._repair()
            self._append(arrays, record, T)
        except BaseException as e:  # an interrupted append leaves a torn tail: drop it next time
            self._needs_repair = True
            if isinstance(e, OSError):
                raise self._failed_write(e, n) from e
            raise
        return n

    def _append(self, arrays: Mapping[str, np.ndarray], record: dict, T: int) -> None:
        """(1) the data, (2) the records, (3) the end: the commit (2-3 under the commit lock)."""
        start, end = self.n_steps, self.n_steps + T
        for k in self.keys:
            a = self._data[k].raw
            a.resize((end, *a.shape[1:]))
            a[start:end] = np.asarray(arrays[k])
        records = self._records + [record]
        n = len(self._ends)
        with self._locks.commit():
            self._write_records(records)  # after all data: a record proves its data is complete
            self._ends_arr.raw.resize((n + 1,))
            self._ends_arr.raw[n] = end
        self._records = records
        ends = np.append(self._ends, end)
        ends.setflags(write=False)
        self._ends = ends

    def _repair(self) -> None:
        """After a failed write: re-read the buffer from disk and drop the torn tail."""
        n = self.n_episodes
        self._attach(_read_state(self.path, _open_root(self.path, "a"), self.keys, shared_lock=False))
        if self.n_episodes != n:
            raise ReplayBufferError(f"{self.path}: {self.n_episodes} committed episodes on disk, "
                                    f"{n} expected after a failed write; reopen the buffer")
        with self._locks.commit():
            self._truncate_tail()
        self._needs_repair = False

    def _failed_write(self, e: OSError, n: int) -> ReplayBufferError:
        """The error for an OS error while appending episode ``n``, with what is on disk now."""
        try:
            state = _read_state(self.path, _open_root(self.path, "r"), self.keys, shared_lock=False)
            probe = ReplayBuffer(self.path, "r", self.version, self.keys, state, None)
            on_disk = probe.n_episodes
        except Exception as check:  # noqa: BLE001 - report, do not mask the write error
            return ReplayBufferError(f"{self.path}: {os_reason(e)} while appending episode {n}; "
                                     f"the buffer could not be re-read to check it: {check}")
        if on_disk == n:
            return ReplayBufferError(
                f"{self.path}: {os_reason(e)} while appending episode {n}: it was not committed, "
                f"and the {n} committed episodes are intact (re-read from disk). Free space (or "
                f"make the file system writable) and add the episode again")
        return ReplayBufferError(f"{self.path}: {os_reason(e)} while appending episode {n}; "
                                 f"{on_disk} committed episodes on disk, {n} expected")

    # ------------------------------------------------------------------ reading
    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    @property
    def n_steps(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_ends(self) -> np.ndarray:
        """(n_episodes,) int64, exclusive end step of each committed episode (read-only)."""
        return self._ends

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self._ends[:-1]]).astype(np.int64)

    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self._ends])).astype(np.int64)

    def _check_episode(self, i: int) -> int:
        n = self.n_episodes
        if not -n <= i < n:
            raise IndexError(f"episode {i} out of range for a buffer of {n} episodes ({self.path})")
        return i % n

    def get_episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Arrays of episode ``i``: key -> (T, *field_shape) numpy."""
        i = self._check_episode(i)
        s, e = int(self.episode_starts[i]), int(self._ends[i])
        return {k: self.zarr_array(k)[s:e] for k in (keys or self.keys)}

    def episode_meta(self, i: int) -> dict:
        """The JSON record of episode ``i`` (a copy)."""
        return json.loads(json.dumps(self._records[self._check_episode(i)]))

    def meta_values(self, name: str, default: Any = None) -> list:
        """``[record.get(name, default) for every committed episode]``."""
        return [r.get(name, default) for r in self._records]

    def zarr_array(self, key: str) -> CheckedArray:
        """The on-disk array of ``key`` behind a :class:`CheckedArray` (reads raise named
        :class:`ReplayBufferError` on damage; ``.raw`` is the zarr array). May extend past
        :attr:`n_steps` in read mode after a crash; slice within ``[0, n_steps)``."""
        if key not in self._data:
            raise KeyError(f"replay buffer {self.path} has no key '{key}'; keys: {list(self.keys)}")
        return self._data[key]

    def __getitem__(self, key: str) -> np.ndarray:
        """All committed steps of ``key``: (n_steps, *field_shape) numpy (reads from disk)."""
        return self.zarr_array(key)[: self.n_steps]

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return self.n_episodes

    def load(self, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """In-memory copy: key -> (n_steps, ...) numpy of the committed steps."""
        return {k: self[k] for k in (keys or self.keys)}

    def __repr__(self) -> str:
        return (f"ReplayBuffer({str(self.path)!r}, mode={self.mode!r}, episodes={self.n_episodes}, "
                f"steps={self.n_steps}, keys={list(self.keys)})")
