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

import json
import os
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import zarr

from forcediff.data.buffer_format import (
    CHECKED_VERSION,
    ENDS_KEY,
    WRITE_ALL_CHUNKS,
    ReplayBufferError,
    buffer_identity,
    check_replaceable,
    clear_buffer_dir,
    records_digest,
    set_attributes,
    write_empty_buffer,
)
from forcediff.data.buffer_locks import LOCK_FILES, WriterLocks, os_reason
from forcediff.data.buffer_state import (
    CheckedArray,
    CommitState,
    InconsistentBuffer,
    check_checksums,
    committed_prefix,
    open_root,
    read_state,
)
from forcediff.data.episode_record import RecordError, episode_record
from forcediff.schema import ALL_FIELDS, SchemaError, episode_value_problem, validate_step_arrays

OPEN_RETRY_S: float = 10.0
"""How long a reader that could not take the commit lock keeps re-reading a changing buffer, s."""
OPEN_RETRY_PAUSE_S: float = 0.1
"""Pause between two such reads, s (longer than a commit's two metadata writes take)."""


def has_content(path: Path, overwrite: bool) -> bool:
    """Whether ``path`` holds anything but lock files, which :meth:`ReplayBuffer.create` then
    replaces: refused (ReplayBufferError) unless ``overwrite`` and ``path`` is a replay buffer."""
    if not (path.is_dir() and any(p.name not in LOCK_FILES for p in path.iterdir())):
        return False
    if not overwrite:
        raise ReplayBufferError(f"{path} already exists and is not empty (pass overwrite=True)")
    check_replaceable(path)
    return True


def checked_episode(keys: tuple[str, ...], arrays: Mapping[str, np.ndarray],
                    meta: Mapping[str, Any] | None) -> tuple[int, dict]:
    """``(T, record)`` of an episode that :meth:`ReplayBuffer.add_episode` may append to a buffer
    of ``keys``: its steps and its record (:func:`forcediff.data.episode_record.episode_record`);
    raises SchemaError or ReplayBufferError as ``add_episode`` documents."""
    extra = [k for k in arrays if k not in keys]
    if extra:
        raise SchemaError(f"unexpected key(s) {extra}; this buffer holds {list(keys)}")
    T = validate_step_arrays(arrays, keys=keys, leading=1, check_finite=True)
    if T < 1:
        raise ReplayBufferError("episode has no steps")
    for k in keys:
        problem = episode_value_problem(k, arrays[k])
        if problem:
            raise SchemaError(f"add_episode: {problem}; episode not written")
    try:
        record = episode_record(meta, T)
    except RecordError as e:
        raise ReplayBufferError(str(e)) from None
    return T, record


class ReplayBuffer:
    """Episodes of schema arrays in a zarr v3 group. Use :meth:`create` or :meth:`open`.

    Attributes:
        path: the directory.
        keys: the data keys every episode holds (subset of :data:`forcediff.schema.ALL_FIELDS`).
        mode: 'r' (read only) or 'a' (append; one writer at a time, held by a file lock until
            :meth:`close`, after which the buffer refuses writes).
    """

    def __init__(self, path: Path, mode: str, version: int, keys: tuple[str, ...],
                 state: CommitState, locks: WriterLocks | None):
        self.path = Path(path)
        self.mode = mode
        self.version = version
        self.keys: tuple[str, ...] = keys
        self._locks = locks
        self._needs_repair = False
        self._attach(state)

    def _attach(self, state: CommitState) -> None:
        """Use the arrays of ``state`` and find its committed prefix."""
        checked = self.version >= CHECKED_VERSION

        def array(a: zarr.Array) -> zarr.Array:
            return a.with_config(WRITE_ALL_CHUNKS) if self.mode == "a" and checked else a

        self._data = {k: CheckedArray(self.path, k, array(a), checked) for k, a in state.data.items()}
        self._meta = state.meta
        self._ends_arr = CheckedArray(self.path, ENDS_KEY, array(state.ends_array), checked)
        self._records, self._ends, self._torn = committed_prefix(self.path, self.version, state,
                                                                 self._ends_arr)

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

        has_content(path, overwrite)  # before taking the lock too: no lock file left in a refusal
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ReplayBufferError(f"{path}: cannot create the buffer: {os_reason(e)}") from e
        locks = WriterLocks(path, ReplayBufferError)
        try:
            with locks.commit():
                if has_content(path, overwrite):
                    clear_buffer_dir(path)
                write_empty_buffer(path, keys, chunk_steps or {})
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
        root = open_root(path, mode)
        version, keys = buffer_identity(path, dict(root.attrs))
        deadline, previous = time.monotonic() + OPEN_RETRY_S, None
        while True:
            # with the writer lock held (mode 'a') nothing else writes: no commit lock needed
            state = read_state(path, root, keys, shared_lock=mode == "r")
            check_checksums(path, version, state)
            try:
                return cls(path, mode, version, keys, state, locks)
            except InconsistentBuffer:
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
        set_attributes(self._meta, attrs)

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
        check_writable(self.path, self.mode, self._locks)
        T, record = checked_episode(self.keys, arrays, meta)
        n = self.n_episodes
        try:
            if self._needs_repair:
                self._repair()
            self._append(arrays, record, T)
        except BaseException as e:  # an interrupted append leaves a torn tail: drop it next time
            self._needs_repair = True
            if isinstance(e, OSError):
                raise failed_write_error(self, e, n) from e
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
        self._attach(read_state(self.path, open_root(self.path, "a"), self.keys, shared_lock=False))
        if self.n_episodes != n:
            raise ReplayBufferError(f"{self.path}: {self.n_episodes} committed episodes on disk, "
                                    f"{n} expected after a failed write; reopen the buffer")
        with self._locks.commit():
            self._truncate_tail()
        self._needs_repair = False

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


def failed_write_error(buffer: ReplayBuffer, e: OSError, n: int) -> ReplayBufferError:
    """The error for an OS error while ``buffer`` appended episode ``n``, with what is on disk now."""
    try:
        state = read_state(buffer.path, open_root(buffer.path, "r"), buffer.keys, shared_lock=False)
        probe = ReplayBuffer(buffer.path, "r", buffer.version, buffer.keys, state, None)
        on_disk = probe.n_episodes
    except Exception as check:  # noqa: BLE001 - report, do not mask the write error
        return ReplayBufferError(f"{buffer.path}: {os_reason(e)} while appending episode {n}; "
                                 f"the buffer could not be re-read to check it: {check}")
    if on_disk == n:
        return ReplayBufferError(
            f"{buffer.path}: {os_reason(e)} while appending episode {n}: it was not committed, "
            f"and the {n} committed episodes are intact (re-read from disk). Free space (or "
            f"make the file system writable) and add the episode again")
    return ReplayBufferError(f"{buffer.path}: {os_reason(e)} while appending episode {n}; "
                             f"{on_disk} committed episodes on disk, {n} expected")


def check_writable(path: Path, mode: str, locks: WriterLocks | None) -> None:
    """Refuse (ReplayBufferError) an append to the buffer at ``path`` opened read-only
    (``mode``), closed (no ``locks``), or copied from a writer without its lock (a fork or a
    pickled copy)."""
    if mode != "a":
        raise ReplayBufferError(f"{path} is open read-only; open(path, mode='a') to append")
    if locks is None:
        raise ReplayBufferError(f"{path}: this ReplayBuffer was closed (its writer lock "
                                f"released); ReplayBuffer.open(path, mode='a') to append again")
    if not locks.held:
        raise ReplayBufferError(f"{path}: this ReplayBuffer does not hold the writer "
                                f"lock (opened for appending by process {locks.pid}; "
                                f"this is process {os.getpid()}: a fork or a pickled copy); "
                                f"open it here with ReplayBuffer.open(path, mode='a')")
