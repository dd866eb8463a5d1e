"""forcediff.testing, the helpers the tests and the reliability cases share: a forked child's
exit status, a kill at the byte the child sends, a save stopped before its k-th replace, zarr
writes logged or failing on cue."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from forcediff.testing.faults import zarr_writes
from forcediff.testing.processes import child, fork_and_kill, killed_at_replace


def test_child_reports_bytes_and_its_exit_status():
    def ok(send):
        send(b"a")

    def fails(send):
        send(b"b")
        raise RuntimeError("in the child")

    with child(ok) as (recv, status):
        assert recv() == b"a" and recv() == b""
    assert status["exit"] == 0
    with child(fails) as (recv, status):
        assert recv() == b"b"
    assert status["exit"] == 1


def _replace_three(folder):
    for i in range(3):
        (folder / f"{i}.tmp").write_text(str(i))
        os.replace(folder / f"{i}.tmp", folder / f"{i}.txt")


@pytest.mark.parametrize("k, want, done", [(2, b"k", ["0.txt"]), (4, b"d", ["0.txt", "1.txt", "2.txt"])])
def test_a_child_killed_before_its_kth_replace_made_only_the_earlier_ones(tmp_path, k, want, done):
    assert fork_and_kill(killed_at_replace, lambda: _replace_three(tmp_path), tmp_path, k) == want
    assert sorted(p.name for p in tmp_path.glob("*.txt")) == done


def test_fork_and_kill_refuses_a_child_that_exited_before_the_kill():
    with pytest.raises(RuntimeError, match="exited"):
        fork_and_kill(lambda wfd: None)


def test_zarr_writes_logs_fails_the_chosen_write_and_restores_zarr(tmp_path):
    import zarr
    import zarr.storage._local as zlocal

    real = zlocal._put
    with zarr_writes() as written:
        zarr.open_array(str(tmp_path / "a"), mode="w", shape=(4,), chunks=(2,), dtype="f4")[:] = 1.0
    assert len(written) == 3 and zlocal._put is real        # zarr.json and two chunks
    with pytest.raises(OSError) as e, zarr_writes(fail_at=2, code=errno.EROFS) as written:
        zarr.open_array(str(tmp_path / "b"), mode="w", shape=(4,), chunks=(2,), dtype="f4")[:] = 2.0
    assert e.value.errno == errno.EROFS and written[0].name == "zarr.json" and zlocal._put is real
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "a"), mode="r")[:], 1.0)
