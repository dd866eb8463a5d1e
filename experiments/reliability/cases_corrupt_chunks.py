"""Chunk files of a replay buffer deleted, truncated, zero-filled or with flipped bytes (a
full disk, a bad copy, bit rot), read through every reader: ``get_episode``, ``buffer[key]``
and the streaming dataset's gathers.

*Refused cleanly*: the read raises ``ReplayBufferError`` naming the key, the chunk file and
the buffer, and the undamaged episodes still read back exactly. Buffers written since format
version 2 checksum every chunk (zarr v3's ``crc32c`` codec) and write every chunk, even an
all-zero one, so a missing chunk is damage rather than zeros. *Data lost*: a damaged chunk
read back as values (zarr returns the fill value for a missing chunk). Not covered: a chunk
file replaced by another *valid* chunk of the same array (a deliberate swap): the checksum
covers a chunk's bytes, not its position.
"""

from __future__ import annotations

import random
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import KEYS, build, episode  # noqa: E402

from forcediff.data.dataset import SequenceDataset  # noqa: E402
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError  # noqa: E402

CLASS_NAME = "corrupt chunks"


def _leaf(path: Path, key: str, i: int) -> Path:
    """The file of chunk ``i`` (time axis) of ``data/<key>``."""
    p = path / "data" / key / "c" / str(i)
    while p.is_dir():
        p = p / "0"
    return p


def _damage(kind: str, rng: random.Random):
    def apply(f: Path) -> None:
        raw = bytearray(f.read_bytes())
        if kind == "delete":
            f.unlink()
        elif kind == "truncate":
            f.write_bytes(bytes(raw[: len(raw) // 2]))
        elif kind == "zero-fill":
            f.write_bytes(bytes(len(raw)))
        elif kind == "flip checksum":
            raw[-1] ^= 0x01
            f.write_bytes(bytes(raw))
        else:  # flip one bit in the compressed body
            i = rng.randrange(16, len(raw) - 4)
            raw[i] ^= 1 << rng.randrange(8)
            f.write_bytes(bytes(raw))
    return apply


def _reads(path: Path, key: str):
    """Every way the library reads ``key``: yields zero-argument readers."""
    buf = ReplayBuffer.open(path)
    yield lambda: [buf.get_episode(i, keys=[key]) for i in range(buf.n_episodes)]
    yield lambda: buf[key]
    ds = SequenceDataset(path, keys=KEYS, in_memory=False)
    yield lambda: [ds.get_batch(np.arange(b, min(b + 32, len(ds)))) for b in range(0, len(ds), 32)]


def _case(kind: str, key: str, chunk: int, seed: int):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "buf.zarr", zero_wrench=(1,))
            want = ReplayBuffer.open(path)[key]
            f = _leaf(path, key, chunk)
            _damage(kind, random.Random(seed))(f)
            for read in _reads(path, key):
                try:
                    got = read()
                except ReplayBufferError as e:
                    msg = str(e)
                    if not (str(path) in msg and f"'{key}' chunk {chunk}" in msg):
                        raise AssertionError(f"error does not name key, chunk and path: {msg}") from e
                    continue
                if not isinstance(got, np.ndarray) or not np.array_equal(got, want):
                    return "lost"
            ep = 0 if chunk > 1 else 4  # an episode outside the damaged chunk reads back exactly
            clean = ReplayBuffer.open(path).get_episode(ep, keys=[key])[key]
            ref = episode(ep)[key]
            return "fine" if np.array_equal(clean, ref) else "lost"
    return run


def cases():
    out = []
    for j, (kind, key, chunk) in enumerate([
        ("delete", "wrench", 1),          # the all-zero episode's chunk
        ("delete", "tactile", 3),
        ("truncate", "action", 2),
        ("zero-fill", "tcp_pose", 1),
        ("flip checksum", "pressure", 0),
        ("flip body bit", "tactile", 2),
        ("flip body bit", "wrench", 3),
        ("flip body bit", "action", 5),
    ]):
        out.append((f"{kind} {key} chunk {chunk}", _case(kind, key, chunk, seed=j)))
    return out
