"""Replay buffer on storage that refuses writes: a read-only file system (EROFS) and a full disk
(ENOSPC). Each is one ReplayBufferError saying what happened, and nothing committed is lost.

The real cases run on a small tmpfs mounted for the test (root only; skipped elsewhere); the
simulated full disk (an ENOSPC raised by zarr's store before each file write of an append)
runs everywhere.
"""

import contextlib
import errno
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError
from forcediff.data.synthetic import synthetic_episode
from forcediff.testing.faults import zarr_writes
from forcediff.testing.processes import tmpfs

KEYS = ("camera", "wrench", "tcp_pose", "action")
CHUNKS = {"camera": 8, "wrench": 64, "tcp_pose": 64, "action": 64}


def _ep(i: int) -> dict:
    return synthetic_episode(20 + i % 5, seed=900 + i, keys=KEYS)


def _assert_episodes(path: Path, n: int) -> None:
    buf = ReplayBuffer.open(path)
    assert buf.n_episodes == n and buf.meta_values("seed") == list(range(n))
    for i in range(n):
        got, want = buf.get_episode(i), _ep(i)
        assert all(got[k].tobytes() == want[k].tobytes() for k in KEYS), f"episode {i} differs"


@contextlib.contextmanager
def _tmpfs(where: Path, size: str):
    """A tmpfs of ``size`` at ``where`` for the test; skips it where none can be mounted."""
    with tmpfs(where, size) as mnt:
        if mnt is None:
            pytest.skip("mounting a tmpfs needs root and the mount privilege")
        yield mnt


def test_read_only_file_system_append_is_one_clear_error_and_reading_works(tmp_path):
    """Unclean before: open(path, 'a') on a read-only file system raised a raw EROFS."""
    with _tmpfs(tmp_path / "ro", "8m") as mnt:
        path = mnt / "b.zarr"
        buf = ReplayBuffer.create(path, keys=KEYS, chunk_steps=CHUNKS)
        for i in range(2):
            buf.add_episode(_ep(i), {"seed": i})
        buf.close()  # a file open for writing keeps a remount read-only from happening
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        with pytest.raises(ReplayBufferError, match=r"cannot open for appending: Read-only file "
                                                    r"system \(EROFS\); .*mode='r'\) reads it"):
            ReplayBuffer.open(path, mode="a")
        with pytest.raises(ReplayBufferError, match=r"Read-only file system \(EROFS\)"):
            ReplayBuffer.create(mnt / "new.zarr")
        _assert_episodes(path, 2)
        assert sorted(p.name for p in path.iterdir())[:2] == [".commit.lock", ".writer.lock"]


def _fill(mnt: Path, leave: int) -> Path:
    """Fill ``mnt`` with a file until about ``leave`` bytes remain."""
    filler = mnt / "filler"
    free = shutil.disk_usage(mnt).free
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave))
    return filler


def test_disk_full_while_appending_loses_nothing_and_says_so(tmp_path):
    """Unclean before: a full disk raised a raw ENOSPC from inside zarr. Now one error says the
    episode was not committed and the committed ones are intact — checked here by reading them
    back, appending after space is freed (same object) and reopening for appending."""
    with _tmpfs(tmp_path / "full", "4m") as mnt:
        path = mnt / "b.zarr"
        buf = ReplayBuffer.create(path, keys=KEYS, chunk_steps=CHUNKS)
        for i in range(2):
            buf.add_episode(_ep(i), {"seed": i})
        filler = _fill(mnt, leave=300_000)  # room for about one episode's camera chunks
        failed_at = None
        for i in range(2, 12):
            try:
                buf.add_episode(_ep(i), {"seed": i})
            except ReplayBufferError as e:
                assert f"No space left on device (ENOSPC) while appending episode {i}: it was " \
                       f"not committed, and the {i} committed episodes are intact" in str(e)
                failed_at = i
                break
        assert failed_at is not None, "the tmpfs never filled up"
        _assert_episodes(path, failed_at)
        filler.unlink()
        buf.add_episode(_ep(failed_at), {"seed": failed_at})
        buf.close()
        _assert_episodes(path, failed_at + 1)
        ReplayBuffer.open(path, mode="a").close()
        assert not list(path.rglob("*.partial"))


@pytest.mark.parametrize("every", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_disk_full_at_every_file_write_of_an_append(tmp_path, every):
    """ENOSPC before each file an append writes (chunks, array zarr.json, records, ends; by
    default the first two, a data chunk, the records and the ends' two): one error, the
    committed episodes intact, and the same writer appends once space is back."""
    base = tmp_path / "base.zarr"
    small = ("wrench", "tcp_pose", "action")
    b = ReplayBuffer.create(base, keys=small, chunk_steps={k: 16 for k in small})
    eps = [synthetic_episode(n, seed=n, keys=small) for n in (21, 13, 14)]
    b.add_episode(eps[0], {"seed": 0})
    b.close()
    dry = tmp_path / "dry.zarr"
    shutil.copytree(base, dry)
    buf = ReplayBuffer.open(dry, mode="a")
    with zarr_writes() as writes:
        buf.add_episode(eps[1], {"seed": 1})
        buf.close()
    assert len(writes) >= 2 * len(small) + 3
    n = len(writes)
    picked = range(1, n + 1) if every else (1, 2, n - 4, n - 2, n - 1, n)
    cases = [(k, errno.ENOSPC) for k in picked] + [(n, errno.EROFS)]
    for k, code in cases:
        path = tmp_path / f"full{k}-{code}.zarr"
        shutil.copytree(base, path)
        buf = ReplayBuffer.open(path, mode="a")
        with zarr_writes(fail_at=k, code=code), pytest.raises(
                ReplayBufferError, match=rf"\({errno.errorcode[code]}\) while appending "
                                         r"episode 1: it was not committed, and the 1 "):
            buf.add_episode(eps[1], {"seed": 1})
        assert ReplayBuffer.open(path).n_episodes == 1, f"failed at write {k} ({writes[k - 1]})"
        buf.add_episode(eps[2], {"seed": 2})  # the same writer, once the disk has room again
        buf.close()
        got = ReplayBuffer.open(path)
        assert got.meta_values("seed") == [0, 2]
        for i, ep in enumerate((eps[0], eps[2])):
            for key in small:
                np.testing.assert_array_equal(got.get_episode(i)[key], ep[key])


def test_an_append_interrupted_by_an_exception_is_dropped_by_the_next_one(tmp_path, monkeypatch):
    """KeyboardInterrupt between the records and the end leaves a torn tail on disk; the
    committed episode reads back and the same writer appends after it."""
    import zarr
    small = ("wrench", "tcp_pose", "action")
    buf = ReplayBuffer.create(tmp_path / "b.zarr", keys=small)
    eps = [synthetic_episode(n, seed=n, keys=small) for n in (9, 11, 7)]
    buf.add_episode(eps[0], {"seed": 0})
    real = zarr.Array.resize

    def interrupt(self, shape):
        if self.shape == (1,):  # the ends array, after the records were written
            raise KeyboardInterrupt
        return real(self, shape)

    monkeypatch.setattr(zarr.Array, "resize", interrupt)
    with pytest.raises(KeyboardInterrupt):
        buf.add_episode(eps[1], {"seed": 1})
    monkeypatch.undo()
    assert ReplayBuffer.open(buf.path).n_episodes == 1
    buf.add_episode(eps[2], {"seed": 2})
    buf.close()
    got = ReplayBuffer.open(buf.path)
    assert got.meta_values("seed") == [0, 2]
    np.testing.assert_array_equal(got.get_episode(1)["action"], eps[2]["action"])
