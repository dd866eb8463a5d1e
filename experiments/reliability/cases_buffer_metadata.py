"""The replay buffer's metadata (``meta/episode_ends``, the episode records in
``meta/zarr.json``, the arrays' lengths) damaged by a crash, a bad copy or a hand edit.

*Refused cleanly*: ``ReplayBuffer.open(path, "r")`` and ``open(path, "a")`` both raise
``ReplayBufferError`` naming the buffer and what disagrees, and nothing on disk changes (an
append-mode open once resized every array to 0 steps when the episode ends were zeroed).
The one state that is repaired is the torn tail a killed writer leaves after its last
committed episode; it must read back as exactly the committed episodes. The records carry a
SHA-256 beside them, so an edited seed or outcome is caught too. The root ``version`` is
checked by type and value (``true`` passed as 1 once, since ``True in (1, 2)``), and a buffer
that carries checksums is never read without them: a version edited back to 1, or a checksum
codec removed from one array's ``zarr.json``, is refused (both once opened the buffer
unchecked, so a deleted chunk read as zeros). Not covered: an edit that
removes the last record *and* the last end together is indistinguishable from a buffer that
never had that episode.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import zarr

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import KEYS, LENGTHS, build  # noqa: E402

from forcediff.data.buffer_locks import LOCK_FILES  # noqa: E402
from forcediff.data.replay_buffer import ENDS_KEY, ReplayBuffer, ReplayBufferError  # noqa: E402

CLASS_NAME = "buffer metadata"


def snapshot(path: Path) -> tuple:
    buf = ReplayBuffer.open(path)
    return (buf.n_episodes, [buf.episode_meta(i) for i in range(buf.n_episodes)],
            [{k: v.tobytes() for k, v in buf.get_episode(i).items()} for i in range(buf.n_episodes)])


def files(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file() and p.name not in LOCK_FILES}


def _ends(fn):
    return lambda p: fn(zarr.open_array(str(p / ENDS_KEY), mode="r+"))


def _json(name, fn):
    def edit(p):
        f = p / name / "zarr.json" if name else p / "zarr.json"
        doc = json.loads(f.read_text())
        fn(doc)
        f.write_text(json.dumps(doc))
    return edit


def _version(v):
    """Root version set to ``v``, a chunk deleted and a seed edited: unchecked, the buffer would
    read the chunk as zeros and accept the seed."""
    def edit(p):
        _json("", lambda d: d["attributes"].__setitem__("version", v))(p)
        (p / "data" / "wrench" / "c" / "1" / "0").unlink()
        _records(lambda at: at["episodes"][0].update(seed=7))(p)
    return edit


def _records(fn):
    def edit(p):
        meta = p / "meta" / "zarr.json"
        doc = json.loads(meta.read_text())
        fn(doc["attributes"])
        meta.write_text(json.dumps(doc))
    return edit


DAMAGE = {
    "ends chunk deleted": lambda p: (p / ENDS_KEY / "c" / "0").unlink(),
    "ends zeroed": _ends(lambda a: a.__setitem__(slice(None), 0)),
    "one end zeroed": _ends(lambda a: a.__setitem__(2, 0)),
    "ends non-monotone": _ends(lambda a: a.__setitem__(slice(1, 3), a[1:3][::-1].copy())),
    "end beyond the data": _ends(lambda a: a.__setitem__(-1, a[-1] + 500)),
    "ends longer than records": _ends(lambda a: a.resize((len(LENGTHS) + 3,))),
    "ends array deleted": lambda p: shutil.rmtree(p / ENDS_KEY),
    "ends zarr.json garbled": lambda p: (p / ENDS_KEY / "zarr.json").write_text("{not json"),
    "records deleted": _records(lambda at: at.pop("episodes")),
    "record dropped from the middle": _records(lambda at: at["episodes"].pop(1)),
    "record length edited": _records(lambda at: at["episodes"][2].update(length=3)),
    "record seed edited": _records(lambda at: at["episodes"][0].update(seed=7)),
    "record length negative": _records(lambda at: at["episodes"][0].update(length=-21)),
    "data array shortened": lambda p: zarr.open_array(str(p / "data" / "wrench"), mode="r+").resize((40, 6)),
    "root keys edited": lambda p: zarr.open_group(str(p), mode="r+").attrs.update({"keys": ["joints"]}),
    "meta zarr.json deleted": lambda p: (p / "meta" / "zarr.json").unlink(),
    "root version true": _version(True),
    "root version edited back to 1": _version(1),
    "root version the string '2'": _version("2"),
    "root version 2.0": _version(2.0),
    "checksum codec removed from one array": _json("data/tactile", lambda d: d.__setitem__(
        "codecs", [c for c in d["codecs"] if c["name"] != "crc32c"])),
}


def _refused_case(name):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "buf.zarr")
            DAMAGE[name](path)
            before = files(path)
            for mode in ("r", "a"):
                try:
                    ReplayBuffer.open(path, mode=mode).close()
                except ReplayBufferError as e:
                    if str(path) not in str(e):
                        raise AssertionError(f"error does not name the buffer: {e}") from e
                else:
                    return "lost"  # opened damaged metadata as if it were data
            return "fine" if files(path) == before else "lost"
    return run


def _torn_tail() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = build(Path(tmp) / "buf.zarr")
        want = snapshot(path)
        for k in KEYS[:3]:  # a writer killed while extending a sixth episode's data
            a = zarr.open_array(str(path / "data" / k), mode="r+")
            a.resize((a.shape[0] + 9, *a.shape[1:]))
        ReplayBuffer.open(path, mode="a").close()
        ok = snapshot(path) == want and all(
            zarr.open_array(str(path / "data" / k), mode="r").shape[0] == sum(LENGTHS) for k in KEYS)
        return "fine" if ok else "lost"


def cases():
    return [(name, _refused_case(name)) for name in DAMAGE] + [
        ("torn tail after the last episode", _torn_tail)]

