"""Content digests of stored payloads and the error of a stored file that fails its checks.

:func:`payload_digest` fingerprints a checkpoint payload or an export's tensors (every
tensor's dtype, shape and bytes, every plain value, with the key paths); a file whose digest
differs from the one written with it is refused with :class:`CheckpointError`.
"""

from __future__ import annotations

import hashlib
from typing import Any, Mapping

import torch

INTEGRITY_KEY = "integrity"
"""The payload entry that holds the digest itself (left out of the digest)."""
DIGEST_ALGORITHM = "sha256"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupt, unsafe or of another format."""


def _digest_update(h, obj: Any) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}{{".encode())
        for k, v in sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, str(kv[0]))):
            h.update(f"{type(k).__name__}:{k!r}=".encode())
            _digest_update(h, v)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(f"{type(obj).__name__}{len(obj)}[".encode())
        for v in obj:
            _digest_update(h, v)
        h.update(b"]")
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def payload_digest(payload: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of a checkpoint payload: every tensor's dtype, shape and bytes and every
    plain value, with the key paths, excluding the ``integrity`` entry itself. Dict order does
    not matter; a single changed bit anywhere does."""
    h = hashlib.new(DIGEST_ALGORITHM)
    _digest_update(h, {k: v for k, v in payload.items() if k != INTEGRITY_KEY})
    return h.hexdigest()
