"""Checkpoint integrity: a `.pt` training checkpoint is read with `torch.load(weights_only=True)`
and carries a SHA-256 digest of every tensor's bytes and every plain value (format version 2),
checked on load. Flipped bytes inside a tensor used to load silently (one weight off by 3264)
and an empty file raised `IndexError`. *Refused cleanly*: `CheckpointError` naming the path,
without torch's advice to retry with `weights_only=False`, and no pickled code run; the temp
file of a save killed midway is removed by the next save. *Data lost*: different content
loaded, or the previous checkpoint destroyed by an interrupted save."""

from __future__ import annotations

import pickle
import sys
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _policy_files import (  # noqa: E402
    pickle_offset,
    same_payload,
    tensor_offset,
    workdir,
    write_checkpoint,
    xor,
)

CLASS_NAME = "checkpoint integrity"


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _load_case(make):
    def run() -> str:
        from forcediff.workspace.checkpoint import CheckpointError, load_checkpoint

        d = workdir()
        good = write_checkpoint(d / "good.pt")
        bad = d / "bad.pt"
        make(good, bad, d)
        try:
            got = load_checkpoint(bad)
        except CheckpointError as e:
            msg = str(e)
            ok = str(bad) in msg and "weights_only" not in msg and not (d / "pwned").exists()
            return "fine" if ok else "lost"
        return "fine" if same_payload(got, load_checkpoint(good)) else "lost"   # a byte nothing reads
    return run


def _write(data_fn):
    def make(good: Path, bad: Path, d: Path) -> None:
        bad.write_bytes(data_fn(good.read_bytes(), good, d))
    return make


def _torch_save(obj_fn):
    def make(good: Path, bad: Path, d: Path) -> None:
        import torch

        torch.save(obj_fn(d), bad)
    return make


def _other_zip(good: Path, bad: Path, d: Path) -> None:
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("a.txt", "hi")


def _payload(d: Path, **edit):
    """A well-formed checkpoint payload with ``edit`` applied (None deletes a key), re-digested."""
    import torch

    from forcediff.workspace.checkpoint import payload_digest

    data = torch.load(write_checkpoint(d / "src.pt"), weights_only=True)
    data.update(edit)
    for k in [k for k, v in edit.items() if v is None]:
        del data[k]
    data["integrity"] = {"algorithm": "sha256", "digest": payload_digest(data)}
    return data


def _killed_save() -> str:
    """A kill during torch.save: the previous file survives, the temp file is removed by the next save."""
    import torch

    from forcediff.workspace import checkpoint as ck

    d = workdir()
    path = write_checkpoint(d / "latest.pt")
    before = path.read_bytes()
    real = ck.torch.save

    def killed(obj, f, *a, **k):
        f.write(b"PK\x03\x04 half")
        raise KeyboardInterrupt

    ck.torch.save = killed
    try:
        write_checkpoint(path)
    except KeyboardInterrupt:
        pass
    finally:
        ck.torch.save = real
    (d / ".latest.pt.k1ll3d.tmp").write_bytes(b"left by a SIGKILL")   # what a hard kill leaves
    intact = path.read_bytes() == before and torch.load(path, weights_only=True)["format"] == ck.FORMAT
    write_checkpoint(path)
    clean = sorted(p.name for p in d.iterdir()) == ["latest.pt"]
    return "fine" if intact and clean else "lost"


def cases():
    return [
        ("64 flipped bytes inside a tensor",
         _load_case(_write(lambda raw, good, d: xor(raw, tensor_offset(good), 64)))),
        ("one flipped bit inside a tensor",
         _load_case(_write(lambda raw, good, d: xor(raw, tensor_offset(good) + 3, 1, 0x01)))),
        ("flipped bytes in the pickled values",
         _load_case(_write(lambda raw, good, d: xor(raw, pickle_offset(good) + 40, 4)))),
        ("one flipped bit in the pickled values",
         _load_case(_write(lambda raw, good, d: xor(raw, pickle_offset(good) + 120, 1, 0x01)))),
        ("empty file", _load_case(_write(lambda raw, good, d: b""))),
        ("truncated to half", _load_case(_write(lambda raw, good, d: raw[: len(raw) // 2]))),
        ("truncated by 1 byte", _load_case(_write(lambda raw, good, d: raw[:-1]))),
        ("a text file", _load_case(_write(lambda raw, good, d: b"epoch: 3\nweights: none\n"))),
        ("a zip that is not a checkpoint", _load_case(_other_zip)),
        ("a pickle that would run code",
         _load_case(_write(lambda raw, good, d: pickle.dumps(_Evil(d / "pwned"))))),
        ("a torch file holding an object that would run code",
         _load_case(_torch_save(lambda d: {"format": "forcediff-checkpoint", "x": _Evil(d / "pwned")}))),
        ("a plain state dict (another format)", _load_case(_torch_save(lambda d: {"weight": [1.0, 2.0]}))),
        ("unknown format_version", _load_case(_torch_save(lambda d: _payload(d, format_version=9)))),
        ("a required key missing (model)", _load_case(_torch_save(lambda d: _payload(d, model=None)))),
        ("a key of the wrong type (modalities)",
         _load_case(_torch_save(lambda d: _payload(d, modalities="all")))),
        ("a digest that is not the content's",
         _load_case(_torch_save(lambda d: {**_payload(d), "integrity": {"algorithm": "sha256",
                                                                         "digest": "0" * 64}}))),
        ("a kill during save", _killed_save),
    ]
