"""Atomic file writes: a kill at any moment leaves the old file or the new one, never half.

Every file the library writes for later reading (checkpoints, exports, summaries, caches,
per-episode records, resume state) goes through :func:`atomic_path`: the content is written
to a temporary file in the same folder (so the final rename stays on one file system),
flushed to disk, and renamed onto the destination. The temporary file gets the permissions
a plain ``open(path, "w")`` would (``0o666`` less the umask the process had when this
module was imported), not ``mkstemp``'s ``0o600``.
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "write_bytes_atomic", "write_text_atomic", "write_json_atomic"]


def _read_umask() -> int:
    """The process's umask. Read once, at import: setting and restoring it per write would
    leave a window in which another thread's new files get no umask at all."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = ".tmp",
                fsync: bool = True) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; on a clean exit rename it onto ``path``.

    Write the content to the yielded path (by name: ``np.savez``, ``safetensors.save_file``,
    ``Path.write_text`` ...). ``suffix`` is the temporary name's ending, for writers that
    insist on one (``".npz"`` for ``np.savez``). With ``fsync`` the content reaches the disk
    before the rename. An exception inside the block removes the temporary file and
    propagates; ``path`` is then untouched. The parent folder is created if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)
        yield tmp
        if fsync:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`). Returns the path."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`)."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def write_json_atomic(path: str | os.PathLike, data: Any, *, fsync: bool = True,
                      **dump_kwargs: Any) -> Path:
    """Write ``data`` as indented JSON plus a final newline to ``path`` atomically.

    ``dump_kwargs`` go to :func:`json.dumps` (default ``indent=2``), e.g. ``default=float``
    for numpy scalars or ``allow_nan=False`` to refuse NaN.
    """
    dump_kwargs.setdefault("indent", 2)
    return write_text_atomic(path, json.dumps(data, **dump_kwargs) + "\n", fsync=fsync)
