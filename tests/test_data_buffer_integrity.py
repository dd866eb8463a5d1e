"""Replay buffer integrity: damaged metadata or chunks are refused by name, never read as data.

Every test runs on a small real zarr buffer on disk, damaged the way a crash, a full disk, a
bad copy or a hand edit would damage it.
"""

import json
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from forcediff.data.buffer_locks import LOCK_FILES
from forcediff.data.dataset import SequenceDataset
from forcediff.data.replay_buffer import ENDS_KEY, ReplayBuffer, ReplayBufferError
from forcediff.data.synthetic import synthetic_episode

KEYS = ("tactile", "wrench", "tcp_pose", "pressure", "action")
CHUNKS = {k: 16 for k in KEYS}
LENGTHS = [21, 13, 30, 17, 25]  # episodes start mid-chunk


def _build(path: Path) -> Path:
    buf = ReplayBuffer.create(path, keys=KEYS, chunk_steps=CHUNKS)
    for i, n in enumerate(LENGTHS):
        ep = synthetic_episode(n, seed=i, keys=KEYS)
        if i == 1:
            ep["wrench"][:] = 0.0  # an all-zero chunk range: must still be written
        buf.add_episode(ep, {"seed": i, "outcome": "success"})
    buf.close()
    return path


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("pristine") / "buf.zarr")


def _snapshot(path: Path) -> dict:
    buf = ReplayBuffer.open(path)
    return {"n": buf.n_episodes, "meta": [buf.episode_meta(i) for i in range(buf.n_episodes)],
            "data": [buf.get_episode(i) for i in range(buf.n_episodes)]}


def _same(a: dict, b: dict) -> bool:
    return (a["n"] == b["n"] and a["meta"] == b["meta"]
            and all(x[k].tobytes() == y[k].tobytes() for x, y in zip(a["data"], b["data"]) for k in KEYS))


def _copy(pristine: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "buf.zarr"
    shutil.copytree(pristine, dst)
    return dst


def _files(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file() and p.name not in LOCK_FILES}


def _edit_ends(path: Path, fn) -> None:
    a = zarr.open_array(str(path / ENDS_KEY), mode="r+")
    fn(a)


def _edit_records(path: Path, fn) -> None:
    meta_json = path / "meta" / "zarr.json"
    doc = json.loads(meta_json.read_text())
    fn(doc["attributes"])
    meta_json.write_text(json.dumps(doc))


METADATA_DAMAGE = {
    "ends_chunk_deleted": lambda p: (p / ENDS_KEY / "c" / "0").unlink(),
    "ends_zeroed": lambda p: _edit_ends(p, lambda a: a.__setitem__(slice(None), 0)),
    "ends_one_zeroed": lambda p: _edit_ends(p, lambda a: a.__setitem__(1, 0)),
    "ends_non_monotone": lambda p: _edit_ends(p, lambda a: a.__setitem__(
        slice(1, 3), a[1:3][::-1].copy())),
    "ends_beyond_data": lambda p: _edit_ends(p, lambda a: a.__setitem__(-1, a[-1] + 500)),
    "ends_longer": lambda p: _edit_ends(p, lambda a: a.resize((len(LENGTHS) + 3,))),
    "ends_array_deleted": lambda p: shutil.rmtree(p / ENDS_KEY),
    "records_deleted": lambda p: _edit_records(p, lambda at: at.pop("episodes")),
    "record_dropped": lambda p: _edit_records(p, lambda at: at["episodes"].pop(1)),
    "record_length_edited": lambda p: _edit_records(p, lambda at: at["episodes"][2].update(length=3)),
    "record_seed_edited": lambda p: _edit_records(p, lambda at: at["episodes"][0].update(seed=7)),
    "data_shorter": lambda p: zarr.open_array(str(p / "data" / "wrench"), mode="r+").resize((40, 6)),
}


@pytest.mark.parametrize("name", sorted(METADATA_DAMAGE))
def test_damaged_metadata_is_refused_in_both_modes_and_append_changes_nothing(pristine, tmp_path, name):
    path = _copy(pristine, tmp_path)
    METADATA_DAMAGE[name](path)
    before = _files(path)
    for mode in ("r", "a"):
        with pytest.raises(ReplayBufferError, match=str(path)):
            ReplayBuffer.open(path, mode=mode)
    assert _files(path) == before  # in particular: no array was resized to 0 steps


def test_torn_tail_after_the_last_episode_is_still_dropped_on_append(pristine, tmp_path):
    path = _copy(pristine, tmp_path)
    want = _snapshot(pristine)
    for k in KEYS:  # a writer killed after extending the data of a sixth episode
        a = zarr.open_array(str(path / "data" / k), mode="r+")
        a.resize((a.shape[0] + 9, *a.shape[1:]))
    assert _same(_snapshot(path), want)
    buf = ReplayBuffer.open(path, mode="a")
    assert all(buf.zarr_array(k).shape[0] == sum(LENGTHS) for k in KEYS)
    buf.close()
    assert _same(_snapshot(path), want)


def test_deleted_or_flipped_chunk_is_a_named_read_error(pristine, tmp_path):
    path = _copy(pristine, tmp_path)
    chunk = path / "data" / "wrench" / "c" / "1" / "0"  # steps 16..31, inside the zero episode
    chunk.unlink()
    buf = ReplayBuffer.open(path)
    with pytest.raises(ReplayBufferError, match=rf"'wrench' chunk 1 \({chunk}\).*missing"):
        buf.get_episode(1)
    ds = SequenceDataset(path, keys=KEYS, in_memory=False)
    with pytest.raises(ReplayBufferError, match="'wrench' chunk 1"):
        for b in range(0, len(ds), 16):
            ds.get_batch(np.arange(b, min(b + 16, len(ds))))
    path2 = _copy(pristine, tmp_path / "flip")
    chunk = path2 / "data" / "tactile" / "c" / "2" / "0" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    chunk.write_bytes(bytes(raw))
    buf = ReplayBuffer.open(path2)
    with pytest.raises(ReplayBufferError, match=rf"{path2}: cannot read 'tactile' chunk 2 .*checksum"):
        buf["tactile"]
    np.testing.assert_array_equal(buf.get_episode(0)["tactile"],
                                  synthetic_episode(LENGTHS[0], seed=0, keys=KEYS)["tactile"])


def test_version_1_buffer_without_checksums_still_opens_and_appends(tmp_path):
    path = tmp_path / "v1.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    eps = [synthetic_episode(n, seed=i, keys=KEYS) for i, n in enumerate(LENGTHS[:2])]
    for k in KEYS:  # the version-1 layout: Blosc only, default (skip all-zero) chunks
        arr = np.concatenate([e[k] for e in eps])
        a = root.create_array(f"data/{k}", shape=arr.shape, chunks=(16, *arr.shape[1:]),
                              dtype=arr.dtype, fill_value=0)
        a[:] = arr
    ends = root.create_array(ENDS_KEY, shape=(2,), chunks=(4096,), dtype=np.int64, fill_value=0)
    ends[:] = np.cumsum(LENGTHS[:2])
    root["meta"].attrs.update({"episodes": [{"seed": i, "length": n} for i, n in enumerate(LENGTHS[:2])]})
    root.attrs.update({"format": "forcediff.replay_buffer", "version": 1, "keys": list(KEYS)})
    buf = ReplayBuffer.open(path, mode="a")
    buf.add_episode(synthetic_episode(LENGTHS[2], seed=2, keys=KEYS), {"seed": 2})
    buf.close()
    buf = ReplayBuffer.open(path)
    assert buf.version == 1 and buf.n_episodes == 3
    for i in range(3):
        np.testing.assert_array_equal(buf.get_episode(i)["action"],
                                      synthetic_episode(LENGTHS[i], seed=i, keys=KEYS)["action"])


# ------------------------------------------------------------------------------ fuzz
def _chunk_files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("c/**/*") if p.is_file())


ACCIDENTS = ("delete", "flip", "flip", "truncate", "metadata", "torn_tail", "stray_partial")


def _damage(path: Path, rng: random.Random, kind: str | None = None) -> str:
    """One random accident; returns its description. ``torn_tail`` and ``stray_partial``
    are what a killed writer leaves: harmless, the data must read back identically."""
    kind = kind or rng.choice(ACCIDENTS)
    if kind == "torn_tail":
        for k in rng.sample(KEYS, rng.randint(1, len(KEYS))):
            a = zarr.open_array(str(path / "data" / k), mode="r+")
            a.resize((a.shape[0] + rng.randint(1, 40), *a.shape[1:]))
        return kind
    if kind == "stray_partial":
        (path / "data" / "wrench" / "c" / "0" / "0.deadbeef.partial").write_bytes(b"half a chunk")
        return kind
    if kind == "metadata":
        name = rng.choice(sorted(METADATA_DAMAGE))
        METADATA_DAMAGE[name](path)
        return name
    f = rng.choice(_chunk_files(path))
    if kind == "delete":
        f.unlink()
    elif kind == "truncate":
        f.write_bytes(f.read_bytes()[: rng.randrange(f.stat().st_size)])
    else:
        raw = bytearray(f.read_bytes())
        for _ in range(rng.randint(1, 4)):
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        f.write_bytes(bytes(raw))
    return f"{kind} {f.relative_to(path)}"


def test_fuzz_damaged_buffers_read_identically_or_raise_naming_key_and_path(pristine, tmp_path):
    """Seeded: 1-3 accidents per trial, then open (r and a) and read everything."""
    rng = random.Random(16)
    want = _snapshot(pristine)
    outcomes = {"identical": 0, "refused": 0}
    for trial in range(24):
        path = _copy(pristine, tmp_path / str(trial))
        if trial == 0:  # the harness itself: a killed writer's leftovers must read back identically
            what = [_damage(path, rng, kind) for kind in ("torn_tail", "stray_partial")]
        else:
            what = [_damage(path, rng) for _ in range(rng.randint(1, 3))]
        for mode in ("r", "a"):
            try:
                got = _snapshot(path) if mode == "r" else (ReplayBuffer.open(path, "a").close(),
                                                           _snapshot(path))[1]
            except ReplayBufferError as e:
                msg = str(e)
                assert str(path) in msg, (what, msg)
                assert any(f"'{k}'" in msg for k in (*KEYS, ENDS_KEY, "episodes")) or "metadata" in msg, \
                    (what, msg)
                outcomes["refused"] += 1
            else:
                assert _same(got, want), f"trial {trial} {what}: silently different data"
                outcomes["identical"] += 1
    assert outcomes["refused"] > 12 and outcomes["identical"] > 0, outcomes


# ------------------------------------------------------------------------------ version
def _edit_json(path: Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("version", [True, 1, "2", 2.0, None, 3])
def test_an_edited_root_version_never_switches_the_checks_off(pristine, tmp_path, version):
    """Reproduction: version ``true`` (``True in (1, 2)``) or 1 opened a checksummed buffer
    unchecked: a deleted chunk then read as zeros and an edited seed was accepted."""
    path = _copy(pristine, tmp_path)
    _edit_json(path / "zarr.json", lambda d: d["attributes"].__setitem__("version", version))
    (path / "data" / "wrench" / "c" / "1" / "0").unlink()
    _edit_records(path, lambda at: at["episodes"][0].update(seed=7))
    for mode in ("r", "a"):
        with pytest.raises(ReplayBufferError, match=str(path) + ".*version") as e:
            ReplayBuffer.open(path, mode=mode)
        want = "checksums" if type(version) is int and version == 1 else "unsupported"
        assert want in str(e.value)


def test_a_checksum_codec_removed_from_one_array_is_refused(pristine, tmp_path):
    path = _copy(pristine, tmp_path)
    _edit_json(path / "data" / "tactile" / "zarr.json",
               lambda d: d.__setitem__("codecs", [c for c in d["codecs"] if c["name"] != "crc32c"]))
    with pytest.raises(ReplayBufferError, match=r"arrays \['data/tactile'\] carry no CRC-32C"):
        ReplayBuffer.open(path)
