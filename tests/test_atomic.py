"""Atomic writes: the destination holds the old content or the new, never a part."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from forcediff.atomic import atomic_path, write_bytes_atomic, write_json_atomic


def test_write_replaces_content_and_leaves_no_temp(tmp_path):
    path = tmp_path / "sub" / "a.json"
    write_json_atomic(path, {"x": 1})
    write_json_atomic(path, {"x": np.float32(2.5)}, default=float)
    assert json.loads(path.read_text()) == {"x": 2.5}
    assert path.read_text().endswith("\n")
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]


def test_failure_inside_the_block_keeps_the_old_file(tmp_path):
    path = tmp_path / "a.bin"
    write_bytes_atomic(path, b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_writers_that_need_a_suffix_and_umask_permissions(tmp_path):
    path = tmp_path / "x.npz"
    with atomic_path(path, suffix=".npz") as tmp:
        assert tmp.name.endswith(".npz") and tmp.parent == tmp_path
        np.savez(tmp, a=np.arange(3))
    with np.load(path) as z:
        assert z["a"].tolist() == [0, 1, 2]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
