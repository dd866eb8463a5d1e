"""ReplayBuffer: layout, metadata, clear errors, and atomic appends under SIGKILL."""

import json
import os
import random
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError, records_digest
from forcediff.data.synthetic import synthetic_episode
from forcediff.safety import Outcome
from forcediff.schema import ALL_FIELDS, SchemaError
from forcediff.testing.processes import fork_and_kill

SMALL_CHUNKS = {"camera": 16, "tactile": 32, "wrench": 32, "tcp_pose": 32, "pressure": 32, "action": 32}
LENGTHS = [37, 23, 41, 30, 19, 44, 26]  # episodes start mid-chunk for every key


def _ep(i):
    return synthetic_episode(LENGTHS[i % len(LENGTHS)], seed=1000 + i)


def _assert_episode_equal(buf, i):
    got = buf.get_episode(i)
    want = _ep(i)
    for k in ALL_FIELDS:
        assert got[k].dtype == want[k].dtype
        assert got[k].tobytes() == want[k].tobytes(), f"episode {i} key {k} differs"


def _make(path, n):
    buf = ReplayBuffer.create(path, chunk_steps=SMALL_CHUNKS)
    for i in range(n):
        buf.add_episode(_ep(i), {"seed": i, "outcome": "success", "source": "sim"})
    return buf


def test_layout_and_metadata(tmp_path):
    path = tmp_path / "buf.zarr"
    buf = _make(path, 3)
    buf.add_episode(_ep(3), {"seed": np.int64(3), "outcome": Outcome.EXCESSIVE_FORCE, "source": "real",
                             "agent": {"name": "expert", "version": 2}})
    buf.close()
    root = zarr.open_group(str(path), mode="r")
    ends = np.cumsum(LENGTHS[:4])
    np.testing.assert_array_equal(root["meta/episode_ends"][:], ends)
    for k, f in ALL_FIELDS.items():
        a = root[f"data/{k}"]
        assert a.shape == (ends[-1], *f.shape) and a.dtype == f.dtype
        assert a.chunks[0] == SMALL_CHUNKS[k]
    buf = ReplayBuffer.open(path)
    assert (buf.n_episodes, buf.n_steps) == (4, ends[-1])
    np.testing.assert_array_equal(buf.episode_ends, ends)
    for i in range(4):
        _assert_episode_equal(buf, i)
    assert buf.meta_values("seed") == [0, 1, 2, 3]
    assert buf.meta_values("outcome") == ["success"] * 3 + ["excessive_force"]
    assert buf.episode_meta(3) == {"seed": 3, "outcome": "excessive_force", "source": "real",
                                   "agent": {"name": "expert", "version": 2}, "length": LENGTHS[3]}
    np.testing.assert_array_equal(buf["wrench"][ends[0]:ends[1]], _ep(1)["wrench"])
    with pytest.raises(ReplayBufferError, match="read-only"):
        buf.add_episode(_ep(4))
    with pytest.raises(IndexError, match="episode 4"):
        buf.get_episode(4)


def test_default_chunks_are_compressed_and_window_sized(tmp_path):
    buf = ReplayBuffer.create(tmp_path / "b.zarr")
    cam = buf.zarr_array("camera")
    assert cam.chunks == (64, 128, 128, 3)
    assert buf.zarr_array("wrench").chunks == (8192, 6)
    assert "lz4" in repr(cam.compressors) and "zstd" in repr(buf.zarr_array("tactile").compressors)


def test_pinned_zarr_rewrites_a_partial_chunk_by_rename_not_in_place(tmp_path):
    """The torn-write argument of replay_buffer.py rests on this store behaviour."""
    a = zarr.create_array(str(tmp_path / "a.zarr"), shape=(6,), chunks=(8,), dtype="i4")
    a[:] = np.arange(6)
    chunk = tmp_path / "a.zarr" / "c" / "0"
    before = os.stat(chunk).st_ino
    a.resize((8,))
    a[6:8] = [6, 7]
    assert os.stat(chunk).st_ino != before  # new file renamed over the old one
    np.testing.assert_array_equal(a[:], np.arange(8))
    assert not list((tmp_path / "a.zarr").rglob("*.partial"))


@pytest.mark.parametrize("bad, match", [
    (lambda e: e.pop("wrench"), "missing key"),
    (lambda e: e.__setitem__("wrench", e["wrench"][:-1]), "length mismatch"),
    (lambda e: e.__setitem__("tactile", e["tactile"].astype(np.float64)), "'tactile': dtype"),
    (lambda e: e.__setitem__("camera", e["camera"][:, :64]), "'camera': shape"),
    (lambda e: e["tcp_pose"].__setitem__((3, 0), np.nan), "'tcp_pose': contains NaN"),
    (lambda e: e["pressure"].__setitem__((0, 0), np.inf), "'pressure': contains NaN or inf"),
    (lambda e: e.__setitem__("joint_pos", np.zeros((len(e["action"]), 7), np.float32)), "unexpected key"),
])
def test_bad_episodes_are_rejected_naming_the_key(tmp_path, bad, match):
    buf = _make(tmp_path / "b.zarr", 1)
    ep = _ep(1)
    bad(ep)
    with pytest.raises(SchemaError, match=match):
        buf.add_episode(ep)
    assert buf.n_episodes == 1
    buf.add_episode(_ep(1))  # a rejected episode leaves the buffer usable
    _assert_episode_equal(buf, 1)


def test_non_json_meta_and_wrong_length_meta_rejected(tmp_path):
    buf = _make(tmp_path / "b.zarr", 0)
    with pytest.raises(ReplayBufferError, match="'obj' is not JSON"):
        buf.add_episode(_ep(0), {"obj": object()})
    with pytest.raises(ReplayBufferError, match="length"):
        buf.add_episode(_ep(0), {"length": 3})
    assert buf.n_episodes == 0


def test_paths_that_are_not_buffers(tmp_path):
    with pytest.raises(ReplayBufferError, match="no such directory"):
        ReplayBuffer.open(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ReplayBufferError, match="not a zarr v3 group"):
        ReplayBuffer.open(tmp_path / "plain")
    zarr.open_group(str(tmp_path / "other.zarr"), mode="w")
    with pytest.raises(ReplayBufferError, match="not a forcediff replay buffer"):
        ReplayBuffer.open(tmp_path / "other.zarr")
    _make(tmp_path / "b.zarr", 1).close()
    with pytest.raises(ReplayBufferError, match="not empty"):
        ReplayBuffer.create(tmp_path / "b.zarr")
    with pytest.raises(ReplayBufferError, match="unknown key"):
        ReplayBuffer.create(tmp_path / "c.zarr", keys=["camera", "joints"])


def test_one_writer_at_a_time(tmp_path):
    buf = _make(tmp_path / "b.zarr", 1)
    with pytest.raises(ReplayBufferError, match="another process"):
        ReplayBuffer.open(tmp_path / "b.zarr", mode="a")
    buf.close()
    ReplayBuffer.open(tmp_path / "b.zarr", mode="a").close()


# ----------------------------------------------------------------------------- SIGKILL
def _child_add_with_kill_point(path, episode, kill_op, kill_put, wfd):
    """Forked writer: append ``episode``; stop dead (await SIGKILL) before op ``kill_op`` of
    (resize | __setitem__ | update_attributes), or half-way through file write ``kill_put``."""
    import zarr.storage._local as zlocal

    counter = {"op": 0, "put": 0}

    def stop():
        os.write(wfd, b"k")
        time.sleep(120)

    def wrap(fn):
        def inner(*a, **kw):
            counter["op"] += 1
            if counter["op"] == kill_op:
                stop()
            return fn(*a, **kw)
        return inner

    real_put = zlocal._put

    def put(path_, value, exclusive=False):
        counter["put"] += 1
        if counter["put"] == kill_put:  # a half-written temp file, as zarr would leave it
            b = bytes(value.as_buffer_like())
            path_.parent.mkdir(parents=True, exist_ok=True)
            with open(path_.with_suffix(".deadbeef.partial"), "wb") as f:
                f.write(b[: len(b) // 2])
            stop()
        return real_put(path_, value, exclusive=exclusive)

    try:
        buf = ReplayBuffer.open(path, mode="a")
        zarr.Array.resize = wrap(zarr.Array.resize)
        zarr.Array.__setitem__ = wrap(zarr.Array.__setitem__)
        zarr.Group.update_attributes = wrap(zarr.Group.update_attributes)
        zlocal._put = put
        buf.add_episode(episode, {"seed": 99})
        os.write(wfd, b"d")
        time.sleep(120)
    except BaseException:
        import traceback
        traceback.print_exc()
    finally:
        os._exit(1)


# 6 keys x (resize, setitem), records, ends resize, ends setitem = 15 ops; 16 = never killed
KILL_POINTS = [(1, 0), (2, 0), (4, 0), (7, 0), (12, 0), (13, 0), (14, 0), (15, 0), (16, 0),
               (0, 1), (0, 3), (0, 9)]


@pytest.mark.parametrize("kill_op, kill_put", KILL_POINTS)
def test_killed_writer_leaves_earlier_episodes_intact(tmp_path, kill_op, kill_put):
    path = tmp_path / "b.zarr"
    n_pre = 3
    _make(path, n_pre).close()
    msg = fork_and_kill(_child_add_with_kill_point, path, _ep(n_pre), kill_op, kill_put)
    committed = msg == b"d"
    assert committed == (kill_op == 16)
    buf = ReplayBuffer.open(path, mode="r")
    assert buf.n_episodes == n_pre + committed
    for i in range(buf.n_episodes):
        _assert_episode_equal(buf, i)
    # appending again repairs the tail (no torn steps, no temp files) and works
    buf = ReplayBuffer.open(path, mode="a")
    assert not list(path.rglob("*.partial"))
    for k in ALL_FIELDS:
        assert buf.zarr_array(k).shape[0] == buf.n_steps
    assert len(zarr.open_group(str(path), mode="r")["meta"].attrs["episodes"]) == buf.n_episodes
    if not committed:
        buf.add_episode(_ep(n_pre), {"seed": 99})
    buf.add_episode(_ep(n_pre + 1), {"seed": 100})
    buf.close()
    buf = ReplayBuffer.open(path)
    assert buf.n_episodes == n_pre + 2
    for i in range(n_pre + 2):
        _assert_episode_equal(buf, i)
    assert buf.meta_values("seed")[-2:] == [99, 100]


def _log_file_writes(monkeypatch) -> list:
    """From now on, record (path, bytes) of every file zarr's LocalStore writes."""
    import zarr.storage._local as zlocal
    real_put = zlocal._put
    writes = []

    def put(path_, value, exclusive=False):
        writes.append((Path(path_), bytes(value.as_buffer_like())))
        return real_put(path_, value, exclusive=exclusive)

    monkeypatch.setattr(zlocal, "_put", put)
    return writes


def test_every_metadata_write_is_a_state_a_reader_accepts(tmp_path, monkeypatch):
    """A kill can land between any two file writes, so each zarr.json the buffer writes must
    be whole on its own: the meta group's records always beside their own hash, the root's
    identity (format, version, keys) all at once. Covers create, appends and a tail repair."""
    writes = _log_file_writes(monkeypatch)
    path = tmp_path / "b.zarr"
    _make(path, 2).close()
    zarr.open_array(str(path / "meta" / "episode_ends"), mode="r+").resize((1,))  # record, no end
    buf = ReplayBuffer.open(path, mode="a")  # repairs the torn tail: rewrites the records
    assert buf.n_episodes == 1
    buf.add_episode(_ep(1), {"seed": 1})
    buf.close()
    meta = [json.loads(b)["attributes"] for p, b in writes if p == path / "meta" / "zarr.json"]
    meta = [a for a in meta if a]  # the group's creation writes it empty, before the root's identity
    for a in meta:
        assert a["episodes_sha256"] == records_digest(a["episodes"])
    assert len(meta) == 1 + 2 + 1 + 1  # create, 2 appends, repair, append: one write each
    assert [len(a["episodes"]) for a in meta] == [0, 1, 2, 1, 2]
    root = [json.loads(b)["attributes"] for p, b in writes if p == path / "zarr.json"]
    assert root[-1]["format"] == "forcediff.replay_buffer"
    assert all(a == {} or set(a) == {"format", "version", "keys"} for a in root)


def test_writer_killed_before_any_file_write_of_an_append(tmp_path, monkeypatch):
    """SIGKILL just before each file ``add_episode`` writes (chunks, array and group
    zarr.json, records, ends), a half-written temp file left behind: the committed episode
    reads back intact and ``mode="a"`` repairs the rest, every time."""
    base = tmp_path / "base.zarr"
    _make(base, 1).close()
    dry = tmp_path / "dry.zarr"
    shutil.copytree(base, dry)
    buf = ReplayBuffer.open(dry, mode="a")
    writes = _log_file_writes(monkeypatch)
    buf.add_episode(_ep(1), {"seed": 99})
    buf.close()
    monkeypatch.undo()
    assert len(writes) >= 2 * len(ALL_FIELDS) + 3
    for k in range(1, len(writes) + 1):
        path = tmp_path / f"kill{k}.zarr"
        shutil.copytree(base, path)
        assert fork_and_kill(_child_add_with_kill_point, path, _ep(1), 0, k) == b"k"
        buf = ReplayBuffer.open(path)
        assert buf.n_episodes == 1, f"killed before write {k} ({writes[k - 1][0].relative_to(dry)})"
        _assert_episode_equal(buf, 0)
        ReplayBuffer.open(path, mode="a").close()
        assert not list(path.rglob("*.partial"))


def _child_append_forever(path, start, wfd):
    buf = ReplayBuffer.open(path, mode="a")
    i = start
    try:
        while True:
            buf.add_episode(_ep(i), {"seed": i})
            os.write(wfd, b"c")
            i += 1
    finally:
        os._exit(1)


def _random_kill_round(path, rng):
    r, w = os.pipe()
    start = ReplayBuffer.open(path).n_episodes
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _child_append_forever(path, start, w)
    os.close(w)
    seen = 0
    want = rng.randint(0, 2)
    while seen < want:
        seen += len(os.read(r, 1))
    time.sleep(rng.uniform(0.0, 0.06))  # land somewhere inside the next add_episode
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    while True:  # commits reported before the kill
        chunk = os.read(r, 64)
        if not chunk:
            break
        seen += len(chunk)
    os.close(r)
    buf = ReplayBuffer.open(path)
    assert start + seen <= buf.n_episodes <= start + seen + 1
    for i in range(buf.n_episodes):
        _assert_episode_equal(buf, i)
    return buf.n_episodes


def test_writer_killed_at_random_times_never_tears_committed_episodes(tmp_path):
    path = tmp_path / "b.zarr"
    _make(path, 1).close()
    rng = random.Random(0)
    for _ in range(5):
        _random_kill_round(path, rng)


@pytest.mark.slow
def test_writer_killed_at_random_times_many_rounds(tmp_path):
    path = tmp_path / "b.zarr"
    _make(path, 1).close()
    rng = random.Random(1)
    for _ in range(20):
        _random_kill_round(path, rng)
