"""Replay buffer under concurrency, with real second processes: every write holds the writer
lock (a closed buffer, a forked copy and an overwrite cannot bypass it), and a reader opening
while another process appends reads one whole commit, never "damage"."""

import contextlib
import os
import time
from pathlib import Path

import pytest

from forcediff.data import buffer_state
from forcediff.data.buffer_locks import COMMIT_LOCK, WRITER_LOCK
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError
from forcediff.data.synthetic import synthetic_episode
from forcediff.testing.buffers import append_until_told
from forcediff.testing.processes import child

KEYS = ("wrench", "tcp_pose", "pressure", "action")
CHUNKS = {k: 8 for k in KEYS}


def _ep(i: int) -> dict:
    return synthetic_episode(5 + i % 7, seed=500 + i, keys=KEYS)


def _make(path: Path, n: int) -> ReplayBuffer:
    buf = ReplayBuffer.create(path, keys=KEYS, chunk_steps=CHUNKS)
    for i in range(n):
        buf.add_episode(_ep(i), {"seed": i})
    return buf


def _assert_episodes(path: Path, n: int | None = None) -> int:
    """The buffer at ``path`` holds episodes 0 .. n-1 exactly as :func:`_ep` made them."""
    buf = ReplayBuffer.open(path)
    if n is not None:
        assert buf.n_episodes == n
    assert buf.meta_values("seed") == list(range(buf.n_episodes))
    for i in range(buf.n_episodes):
        got, want = buf.get_episode(i), _ep(i)
        assert all(got[k].tobytes() == want[k].tobytes() for k in KEYS), f"episode {i} differs"
    return buf.n_episodes


def _try_append_open(path, send):
    """In a child: open ``path`` for appending; send ``r`` when refused, ``x`` when it opened."""
    try:
        ReplayBuffer.open(path, mode="a")
    except ReplayBufferError:
        send(b"r")
    else:
        send(b"x")


def _hold_writer(path, wait_s, send):
    """Open ``path`` for appending, say so, hold it ``wait_s``, append one episode, exit."""
    buf = ReplayBuffer.open(path, mode="a")
    send(b"o")
    time.sleep(wait_s)
    buf.add_episode(_ep(buf.n_episodes), {"seed": buf.n_episodes})
    buf.close()
    send(b"d")


# ----------------------------------------------------------------- writers and the lock
def test_closed_buffer_refuses_writes_while_a_second_writer_appends(tmp_path):
    """Reproduction: after close(), add_episode wrote without the lock beside a second writer
    and 5 of 10 episodes vanished."""
    path = tmp_path / "b.zarr"
    first = _make(path, 1)
    first.close()
    with child(_hold_writer, path, 0.3) as (recv, status):
        assert recv() == b"o"
        for _ in range(5):
            with pytest.raises(ReplayBufferError, match="was closed"):
                first.add_episode(_ep(1), {"seed": 1})
        assert recv() == b"d"
    assert status["exit"] == 0
    _assert_episodes(path, 2)
    first.close()  # closing twice is harmless
    with pytest.raises(ReplayBufferError, match="was closed"):
        first.add_episode(_ep(2), {"seed": 2})


def test_context_manager_exit_closes_for_writing(tmp_path):
    with _make(tmp_path / "b.zarr", 1) as buf:
        buf.add_episode(_ep(1), {"seed": 1})
    with pytest.raises(ReplayBufferError, match="was closed"):
        buf.add_episode(_ep(2), {"seed": 2})
    _assert_episodes(tmp_path / "b.zarr", 2)


def test_overwrite_while_another_process_holds_the_writer_lock_is_refused(tmp_path):
    """Reproduction: create(path, overwrite=True) beside a writer succeeded and left a buffer
    that no longer opened."""
    path = tmp_path / "b.zarr"
    _make(path, 3).close()
    with child(_hold_writer, path, 0.3) as (recv, status):
        assert recv() == b"o"
        with pytest.raises(ReplayBufferError, match="open for appending by another writer"):
            ReplayBuffer.create(path, keys=KEYS, overwrite=True)
        assert _assert_episodes(path) == 3  # still whole while the writer holds it
        assert recv() == b"d"
    assert status["exit"] == 0
    _assert_episodes(path, 4)


def test_overwrite_keeps_the_lock_so_no_second_writer_gets_in_meanwhile(tmp_path):
    """zarr's mode='w' deletes the directory, lock file included: a second writer would then
    lock a new file. The overwrite keeps the lock files and holds them."""
    path = tmp_path / "b.zarr"
    _make(path, 2).close()
    inode = os.stat(path / WRITER_LOCK).st_ino
    fresh = ReplayBuffer.create(path, keys=KEYS, chunk_steps=CHUNKS, overwrite=True)
    assert os.stat(path / WRITER_LOCK).st_ino == inode and (path / COMMIT_LOCK).is_file()
    assert fresh.n_episodes == 0

    with child(_try_append_open, path) as (recv, _):
        assert recv() == b"r"
    fresh.add_episode(_ep(0), {"seed": 0})
    fresh.close()
    _assert_episodes(path, 1)


@pytest.mark.parametrize("content", ["notes.txt", "a zarr group of another kind"])
def test_overwrite_replaces_only_a_replay_buffer(tmp_path, content):
    path = tmp_path / "dir"
    if content == "notes.txt":
        path.mkdir()
        (path / "notes.txt").write_text("mine")
    else:
        import zarr
        zarr.open_group(str(path), mode="w").attrs["format"] = "someone.else"
    before = sorted(p.name for p in path.iterdir())
    with pytest.raises(ReplayBufferError, match="not a forcediff replay buffer"):
        ReplayBuffer.create(path, overwrite=True)
    assert sorted(p.name for p in path.iterdir()) == before  # not even a lock file left there
    with pytest.raises(ReplayBufferError, match="not empty"):
        ReplayBuffer.create(path)
    assert sorted(p.name for p in path.iterdir()) == before
    (tmp_path / "file").write_text("x")
    with pytest.raises(ReplayBufferError, match="is a file"):
        ReplayBuffer.create(tmp_path / "file", overwrite=True)


def test_overwrite_of_a_killed_create_is_allowed(tmp_path):
    """A create killed before the root's identity was written leaves a zarr group without
    attributes: not a buffer (it does not open), but replaceable."""
    import zarr
    path = tmp_path / "b.zarr"
    zarr.open_group(str(path), mode="w").create_group("data")
    with pytest.raises(ReplayBufferError, match="not a forcediff replay buffer"):
        ReplayBuffer.open(path)
    ReplayBuffer.create(path, keys=KEYS, overwrite=True).close()
    assert ReplayBuffer.open(path).n_episodes == 0


def test_forked_child_cannot_append_through_the_parents_buffer_nor_unlock_it(tmp_path):
    """A fork inherits the writer's lock descriptors: appending through them would be a second
    unlocked writer, and its close() (or garbage collection) used to release the parent's lock."""
    path = tmp_path / "b.zarr"
    buf = _make(path, 1)

    def in_child(send):
        try:
            buf.add_episode(_ep(1), {"seed": 1})
        except ReplayBufferError as e:
            send(b"r" if "does not hold the writer lock" in str(e) else b"?")
        else:
            send(b"x")
        buf.close()
        send(b"c")

    with child(in_child) as (recv, status):
        assert recv() + recv() == b"rc"
    assert status["exit"] == 0

    with child(_try_append_open, path) as (recv, _):
        assert recv() == b"r"  # the parent's lock survived the child's close
    buf.add_episode(_ep(1), {"seed": 1})
    buf.close()
    _assert_episodes(path, 2)


# ----------------------------------------------------------------- readers during appends
def _numbered(i: int) -> tuple[dict, dict]:
    """Episode ``i`` as :func:`_ep` makes it, with its seed: what the appending child adds."""
    return _ep(i), {"seed": i}


def _slow_node_reads(monkeypatch, pause_s=0.010):
    """Every zarr node a reader opens takes ``pause_s`` longer (a loaded machine, a slow
    disk): the reads of one open spread over tens of milliseconds, so appends land in between
    (the reader before the commit lock then failed about 1 open in 8: 25 opens all passing
    had a chance of about 3 %)."""
    import zarr
    real = zarr.Group.__getitem__

    def slow(self, key):
        time.sleep(pause_s)
        return real(self, key)

    monkeypatch.setattr(zarr.Group, "__getitem__", slow)


def _open_while_appending(path: Path, n_opens: int) -> int:
    """Open ``path`` read-only ``n_opens`` times while a child appends; every open must
    succeed and read a whole prefix, its newest episode exactly as written. Returns the number
    of episodes the opens saw appended."""
    stop_r, stop_w = os.pipe()
    first = last = ReplayBuffer.open(path).n_episodes
    with child(append_until_told, path, _numbered, stop_r) as (recv, status):
        assert recv() == b"o"
        for _ in range(n_opens):
            buf = ReplayBuffer.open(path)
            n = buf.n_episodes
            assert n >= last and buf.meta_values("seed") == list(range(n))
            got, want = buf.get_episode(n - 1), _ep(n - 1)  # the newest commit is whole
            assert all(got[k].tobytes() == want[k].tobytes() for k in KEYS)
            last = n
        os.write(stop_w, b"s")
        assert recv() == b"d"
    os.close(stop_r)
    os.close(stop_w)
    assert status["exit"] == 0
    return last - first


def test_readers_opening_during_appends_read_whole_commits(tmp_path, monkeypatch):
    """Reproduction: open('r') read the records and the ends at different moments and reported
    an append in between as damage ('restore from a copy'), 3 of 413 opens under load."""
    path = tmp_path / "b.zarr"
    _make(path, 1).close()
    _slow_node_reads(monkeypatch)
    assert _open_while_appending(path, 25) > 5  # appends landed between the opens
    _assert_episodes(path)


@pytest.mark.slow
def test_readers_without_the_commit_lock_retry_until_two_reads_agree(tmp_path, monkeypatch):
    """The fallback for a file system without flock: the reader reads the ends, then the
    records, then the data (the reverse of the writer's order) and re-reads a changing state."""

    @contextlib.contextmanager
    def no_lock(path, wait_s=0.0):
        yield False

    monkeypatch.setattr(buffer_state, "shared_commit_lock", no_lock)
    path = tmp_path / "b.zarr"
    _make(path, 1).close()
    _slow_node_reads(monkeypatch)
    assert _open_while_appending(path, 25) > 5
    _assert_episodes(path)


def test_damage_is_still_refused_at_once_by_a_reader(tmp_path):
    """Retrying is only for a changing buffer: static damage raises on the first locked read
    (and without the lock, once two reads agree)."""
    import zarr
    path = tmp_path / "b.zarr"
    _make(path, 3).close()
    zarr.open_array(str(path / "meta" / "episode_ends"), mode="r+")[1] = 0
    t0 = time.monotonic()
    with pytest.raises(ReplayBufferError, match="inconsistent replay buffer metadata"):
        ReplayBuffer.open(path)
    assert time.monotonic() - t0 < 1.0
    os.unlink(path / COMMIT_LOCK)  # no lock file: the lockless path
    with pytest.raises(ReplayBufferError, match="inconsistent replay buffer metadata"):
        ReplayBuffer.open(path)
    assert not (path / COMMIT_LOCK).exists()  # a reader creates nothing


def test_a_pickled_writer_holds_no_descriptor_and_cannot_append(tmp_path):
    """A buffer sent to a spawned worker: its lock descriptors' numbers would name unrelated
    files there, so the copy carries none; it reads, and refuses to append."""
    import pickle
    path = tmp_path / "b.zarr"
    buf = _make(path, 2)
    copy = pickle.loads(pickle.dumps(buf))
    assert copy._locks.writer_fd is None and copy._locks.commit_fd is None
    assert copy.get_episode(1)["action"].tobytes() == _ep(1)["action"].tobytes()
    with pytest.raises(ReplayBufferError, match="does not hold the writer lock.*a pickled copy"):
        copy.add_episode(_ep(2), {"seed": 2})
    copy.close()  # closes nothing of the original's
    buf.add_episode(_ep(2), {"seed": 2})
    buf.close()
    _assert_episodes(path, 3)
