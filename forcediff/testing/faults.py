"""Storage faults on cue: zarr's local store writing files as usual, logging each, or raising
an ``OSError`` (a full disk: ENOSPC; a file system turned read-only: EROFS) before one of them."""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path


@contextlib.contextmanager
def zarr_writes(fail_at: int | None = None, code: int = errno.ENOSPC):
    """For the block, log every file zarr's local store writes and, when ``fail_at`` is given,
    raise ``OSError(code)`` in place of the ``fail_at``-th write (1-based) of the block.

    Yields the list of the paths zarr has asked to write so far, in the order asked (the failed
    one included; zarr may write an array's chunks concurrently). zarr's own writer is back when
    the block ends."""
    import zarr.storage._local as zlocal

    real, written = zlocal._put, []

    def put(path, value, exclusive=False):
        written.append(Path(path))
        if len(written) == fail_at:
            raise OSError(code, os.strerror(code), str(path))
        return real(path, value, exclusive=exclusive)

    zlocal._put = put
    try:
        yield written
    finally:
        zlocal._put = real
