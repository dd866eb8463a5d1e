"""Reading a replay buffer's committed state from disk: one consistent read of the episode ends,
the records and the data arrays (:class:`CommitState`), the check that its arrays carry the
checksums its version promises, and read access to an array that turns damage into named
errors (:class:`CheckedArray`)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec

from forcediff.data.buffer_format import CHECKED_VERSION, ENDS_KEY, ReplayBufferError, records_digest
from forcediff.data.buffer_locks import shared_commit_lock
from forcediff.schema import ALL_FIELDS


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


class InconsistentBuffer(ReplayBufferError):
    """The metadata read disagree (damage, or a commit read half-way without the lock)."""


@dataclass
class CommitState:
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


def open_root(path: Path, mode: str) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode="r" if mode == "r" else "r+", zarr_format=3)
    except Exception as e:  # zarr raises several types for a non-group path
        raise ReplayBufferError(f"{path} is not a zarr v3 group (not a replay buffer): {e}") from e


def checked_node(path: Path, root: zarr.Group, name: str) -> zarr.Array:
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


def read_state(path: Path, root: zarr.Group, keys: tuple[str, ...], shared_lock: bool) -> CommitState:
    """Read the commit state now: ``meta/episode_ends`` (metadata and values), then the records
    (``meta/zarr.json``) — both under the shared commit lock when ``shared_lock`` — then the
    data arrays' metadata (the data only grows, so its lengths read after the records cover them)."""
    with (shared_commit_lock(path) if shared_lock else contextlib.nullcontext(True)) as locked:
        ends_array, ends, meta, meta_attrs = read_commit(path, root)
    data = {k: checked_node(path, root, f"data/{k}") for k in keys}
    return CommitState(ends_array, ends, meta, meta_attrs, data, locked)


def read_commit(path: Path, root: zarr.Group) -> tuple:
    """``meta/episode_ends`` (array, values), then the meta group and its attributes."""
    ends_array = checked_node(path, root, ENDS_KEY)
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


def has_checksum(a: zarr.Array) -> bool:
    return any(isinstance(c, Crc32cCodec) for c in a.metadata.codecs)


def check_checksums(path: Path, version: int, state: CommitState) -> None:
    """A version-2 buffer must checksum every array; a version-1 buffer must carry no checksum
    (a version edited back to 1 would otherwise read a checksummed buffer without its checks)."""
    arrays = {ENDS_KEY: state.ends_array, **{f"data/{k}": a for k, a in state.data.items()}}
    if version >= CHECKED_VERSION:
        missing = [n for n, a in arrays.items() if not has_checksum(a)]
        if missing:
            raise ReplayBufferError(f"{path}: version-{version} buffer whose arrays {missing} carry "
                                    f"no CRC-32C checksum codec (edited zarr.json?); refused")
    else:
        marks = [n for n, a in arrays.items() if has_checksum(a)]
        marks += ["meta: episodes_sha256"] if "episodes_sha256" in state.meta_attrs else []
        if marks:
            raise ReplayBufferError(f"{path}: root attribute version is 1 but the buffer carries "
                                    f"version-{CHECKED_VERSION} checksums ({', '.join(marks)}): the "
                                    f"version was edited; refused (it would be read unchecked)")


def inconsistent(path: Path, what: str) -> ReplayBufferError:
    """The error for metadata that disagree (:class:`InconsistentBuffer`), naming ``what``."""
    return InconsistentBuffer(f"{path}: inconsistent replay buffer metadata ({what}); "
                              f"nothing was changed. Only a torn last episode is ever dropped: "
                              f"restore '{ENDS_KEY}' and meta/zarr.json from a copy")


def committed_prefix(path: Path, version: int, state: CommitState, ends_arr: CheckedArray
                     ) -> tuple[list[dict], np.ndarray, bool]:
    """Find the committed prefix and check that everything beyond it is a torn tail.

    Committed: episode k whose ``episode_ends[k]`` equals the cumulative sum of the records'
    lengths (all > 0) and lies within every data array. ``add_episode`` writes data, then
    the record, then the end, so a killed writer leaves at most one record and one end
    beyond the committed prefix (an end only after its record, and still holding the fill
    value 0 while unwritten), and data arrays at least
    as long as the committed steps (the new record's steps too once it is written). Any
    other state is damage and raises :class:`ReplayBufferError`, whatever the mode.

    Returns:
        ``(records, ends, torn)``: the committed records, their episode ends (read-only int64)
        and whether anything lies beyond them (a torn tail). ``ends_arr``: the ends' array,
        whose committed values are read once through its checks.
    """
    attrs = state.meta_attrs
    records = attrs.get("episodes", None)
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise inconsistent(path, "meta attribute 'episodes' is missing or not a list of records")
    if version >= CHECKED_VERSION and attrs.get("episodes_sha256") != records_digest(records):
        raise inconsistent(path, "the episode records in meta/zarr.json do not match their "
                                 "stored hash 'episodes_sha256' (edited or damaged)")
    lengths = []
    for i, r in enumerate(records):
        v = r.get("length")
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise inconsistent(path, f"episode {i} record has length {v!r}; must be an int >= 1")
        lengths.append(v)
    ends = state.ends
    cum = np.cumsum(np.asarray(lengths, dtype=np.int64))
    data_len = {k: int(a.shape[0]) for k, a in state.data.items()}
    shortest = min(data_len.values())
    m = min(len(records), len(ends))
    ok = (ends[:m] == cum[:m]) & (ends[:m] <= shortest)
    n = int(np.argmin(ok)) if not ok.all() else m
    if n:  # the committed ends must be real, checksummed bytes
        ends_arr[0:n]
    steps = int(cum[n - 1]) if n else 0
    extra_records, extra_ends = len(records) - n, len(ends) - n
    torn_end_ok = extra_ends == 0 or int(ends[n]) == 0  # resized, value not yet written
    if (extra_records not in (0, 1) or extra_ends not in (0, 1) or extra_ends > extra_records
            or not torn_end_ok):
        where = (f"episode_ends[{n}] = {int(ends[n])}, records say {int(cum[n])}"
                 if n < m else f"{len(records)} records, {len(ends)} episode_ends")
        raise inconsistent(path, f"{n} episodes agree, then {extra_records} more record(s) and "
                                 f"{extra_ends} more end(s): {where}")
    need = steps + (lengths[n] if extra_records else 0)
    short = {k: v for k, v in data_len.items() if v < need}
    if short:
        raise inconsistent(path, f"data arrays {short} are shorter than the {need} steps "
                                 f"the records describe")
    committed = ends[:n].copy()
    committed.setflags(write=False)
    torn = bool(extra_records or extra_ends or any(v != steps for v in data_len.values()))
    return records[:n], committed, torn
