"""Checkpoint files: atomic writes, weights_only loading, an integrity digest, clear errors for every
unreadable file (never torch's advice to drop weights_only), a seeded fuzz of the loader, RNG states
that restore exactly, stale temp files cleaned, and only registered `_target_`s."""

from __future__ import annotations

import os
import pickle
import random

import numpy as np
import pytest
import torch

from forcediff.stored.targets import TargetError
from forcediff.workspace import checkpoint as ck
from forcediff.workspace.checkpoint import CheckpointError, load_checkpoint, same_payload, save_checkpoint


def _payload(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    model(torch.randn(2, 4, generator=g)).sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5)
    return {"config_yaml": "a: 1\n", "modalities": {"wrench": True, "tactile": False},
            "model": model.state_dict(), "ema_model": None, "optimizer": opt.state_dict(),
            "lr_scheduler": sched.state_dict(), "shapes": {"action": [8]},
            "rng": [ck.rng_state()], "progress": {"epoch": 1, "global_step": 3, "best_val_loss": 0.5}}


def test_roundtrip_is_plain_tensors_and_values(tmp_path):
    p = save_checkpoint(_payload(), tmp_path / "ckpt" / "latest.pt")
    # the documented loader path: torch.load(weights_only=True) must accept it as is
    raw = torch.load(p, weights_only=True)
    assert raw["format"] == ck.FORMAT and raw["format_version"] == ck.FORMAT_VERSION
    data = load_checkpoint(p)
    ref = _payload()
    for k, v in ref["model"].items():
        assert torch.equal(data["model"][k], v)
    assert data["optimizer"]["param_groups"][0]["betas"] == (0.95, 0.999)
    assert data["modalities"] == {"wrench": True, "tactile": False}
    # no temp files left beside it
    assert sorted(os.listdir(p.parent)) == ["latest.pt"]


def test_crash_during_write_keeps_the_previous_file(tmp_path, monkeypatch):
    p = save_checkpoint(_payload(0), tmp_path / "latest.pt")
    before = p.read_bytes()

    def boom(obj, f, *a, **k):
        f.write(b"partial garbage")
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(ck.torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(_payload(1), p)
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["latest.pt"]


def test_truncated_checkpoint_gives_a_clear_error(tmp_path):
    p = save_checkpoint(_payload(), tmp_path / "latest.pt")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"latest\.pt.*(truncated|corrupt)"):
        load_checkpoint(p)


def test_corrupt_bytes_and_missing_file_give_clear_errors(tmp_path):
    p = tmp_path / "junk.pt"
    p.write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match=r"junk\.pt"):
        load_checkpoint(p)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_other_formats_and_versions_are_refused(tmp_path):
    p = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, p)
    with pytest.raises(CheckpointError, match="not a forcediff checkpoint"):
        load_checkpoint(p)
    torch.save({**_payload(), "format": ck.FORMAT, "format_version": 999}, p)
    with pytest.raises(CheckpointError, match="format_version 999"):
        load_checkpoint(p)


class _Evil:
    """Unpickling this would create a marker file (stand-in for arbitrary code)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_loading_runs_no_pickled_code(tmp_path):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pt"
    payload = {**_payload(), "format": ck.FORMAT, "format_version": ck.FORMAT_VERSION,
               "extra": _Evil(marker)}
    torch.save(payload, p)
    with pytest.raises(CheckpointError, match="refused and never run"):
        load_checkpoint(p)
    assert not marker.exists()
    # a plain pickle file (not a torch zip) is refused too, without running it
    with open(p, "wb") as f:
        pickle.dump(_Evil(marker), f)
    with pytest.raises(CheckpointError):
        load_checkpoint(p)
    assert not marker.exists()


def test_rng_state_restores_every_generator_exactly():
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    state = ck.rng_state()
    a = (torch.rand(5), np.random.rand(5), [random.random() for _ in range(5)], np.random.randn(3))
    ck.set_rng_state(state)
    b = (torch.rand(5), np.random.rand(5), [random.random() for _ in range(5)], np.random.randn(3))
    assert torch.equal(a[0], b[0])
    assert np.array_equal(a[1], b[1]) and a[2] == b[2] and np.array_equal(a[3], b[3])


def test_rng_state_survives_weights_only_roundtrip(tmp_path):
    np.random.randn(1)  # leave a cached gaussian in numpy's state
    state = ck.rng_state()
    p = tmp_path / "rng.pt"
    torch.save(state, p)
    back = torch.load(p, weights_only=True)
    ck.set_rng_state(back)
    x = np.random.rand(3), torch.rand(3)
    ck.set_rng_state(state)
    y = np.random.rand(3), torch.rand(3)
    assert np.array_equal(x[0], y[0]) and torch.equal(x[1], y[1])


def test_build_policy_refuses_unregistered_targets():
    with pytest.raises(TargetError, match="not a registered target"):
        ck.build_policy({"_target_": "os.system", "command": "echo hi"}, {"wrench": 1, "tactile": 0})
    with pytest.raises(TargetError, match=r"policy\.encoder\._target_"):
        ck.build_policy({"_target_": "forcediff.model.policy.DiffusionPolicy",
                         "encoder": {"_target_": "builtins.eval"}}, {"wrench": 1, "tactile": 0})


def test_objects_are_refused_at_save_time_naming_the_key(tmp_path):
    with pytest.raises(TypeError, match=r"checkpoint\.meta\.version.*TorchVersion"):
        save_checkpoint({**_payload(), "meta": {"version": torch.__version__}}, tmp_path / "x.pt")
    with pytest.raises(TypeError, match=r"checkpoint\.arr.*ndarray"):
        save_checkpoint({**_payload(), "arr": np.zeros(3)}, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_best_linked_to_latest_survives_latest_being_replaced(tmp_path):
    latest, best = tmp_path / "latest.pt", tmp_path / "best.pt"
    save_checkpoint(_payload(0), latest)
    ck.link_checkpoint(latest, best)
    assert load_checkpoint(best)["progress"] == load_checkpoint(latest)["progress"]
    first = best.read_bytes()
    save_checkpoint(_payload(1), latest)  # a later epoch replaces latest, best keeps its bytes
    assert best.read_bytes() == first and latest.read_bytes() != first
    assert sorted(os.listdir(tmp_path)) == ["best.pt", "latest.pt"]


# ----------------------------------------------------------------------------- integrity
def _tensor_offset(path) -> int:
    """Byte offset of the first tensor's data inside a torch zip checkpoint."""
    import struct
    import zipfile

    raw = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if "/data/" in i.filename)
    n, m = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    return info.header_offset + 30 + n + m


def test_changed_bytes_inside_a_tensor_are_refused(tmp_path):
    p = save_checkpoint(_payload(), tmp_path / "latest.pt")
    raw = bytearray(p.read_bytes())
    off = _tensor_offset(p)
    raw[off:off + 8] = bytes(b ^ 0x5A for b in raw[off:off + 8])
    p.write_bytes(bytes(raw))
    assert not torch.equal(torch.load(p, weights_only=True)["model"]["weight"], _payload()["model"]["weight"])
    with pytest.raises(CheckpointError, match=r"latest\.pt is corrupt: its content digest"):
        load_checkpoint(p)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_every_unreadable_file_is_a_checkpoint_error_naming_the_path(tmp_path):
    """Empty, text, another zip, truncated, pickled code, a plain pickle, another dict, missing
    and mistyped keys: one error type, the path named, never torch's weights_only advice."""
    import zipfile

    good = save_checkpoint(_payload(), tmp_path / "good.pt").read_bytes()
    cases = {"empty": b"", "text": b"hello world\n", "truncated": good[: len(good) // 3],
             "zip header only": b"PK\x03\x04 truncated", "pickle": pickle.dumps(_Evil(tmp_path / "pwned"))}
    for name, data in cases.items():
        (tmp_path / f"{name}.pt").write_bytes(data)
    with zipfile.ZipFile(tmp_path / "other zip.pt", "w") as z:
        z.writestr("a.txt", "hi")
    torch.save({**_payload(), "format": ck.FORMAT, "format_version": ck.FORMAT_VERSION,
                "extra": _Evil(tmp_path / "pwned")}, tmp_path / "evil.pt")
    for name, bad in (("no model", {"model": None}), ("text modalities", {"modalities": "all"}),
                      ("model of strings", {"model": {"w": "x"}})):
        payload = _payload()
        payload.update(bad)
        if bad[next(iter(bad))] is None:
            del payload["model"]
        torch.save({**payload, "format": ck.FORMAT, "format_version": ck.FORMAT_VERSION,
                    "integrity": {"algorithm": "sha256", "digest": ck.payload_digest(
                        {**payload, "format": ck.FORMAT, "format_version": ck.FORMAT_VERSION})}},
                   tmp_path / f"{name}.pt")
    files = sorted(p for p in tmp_path.glob("*.pt") if p.name != "good.pt")
    assert len(files) == 10
    for f in files:
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(f)
        msg = str(e.value)
        assert str(f) in msg and "weights_only" not in msg and "Re-running" not in msg, msg
        assert e.value.__cause__ is None
    assert not (tmp_path / "pwned").exists()


def test_version_1_checkpoints_still_load_unverified(tmp_path):
    p = tmp_path / "old.pt"
    torch.save({**_payload(), "format": ck.FORMAT, "format_version": 1}, p)
    with pytest.warns(UserWarning, match="loaded unverified"):
        data = load_checkpoint(p)
    assert data["progress"]["epoch"] == 1


def _mutate(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    kind = ["flip", "flip bytes", "truncate", "insert", "delete"][rng.integers(5)]
    i = int(rng.integers(len(data)))
    if kind == "flip":
        return kind, data[:i] + bytes([data[i] ^ (1 << int(rng.integers(8)))]) + data[i + 1:]
    if kind == "flip bytes":
        n = int(rng.integers(1, 65))
        return kind, data[:i] + bytes(b ^ 0xFF for b in data[i:i + n]) + data[i + n:]
    if kind == "truncate":
        return kind, data[:i]
    if kind == "insert":
        return kind, data[:i] + rng.bytes(int(rng.integers(1, 17))) + data[i:]
    return kind, data[:i] + data[i + int(rng.integers(1, 17)):]


def test_fuzz_the_loader_every_outcome_is_identical_or_a_checkpoint_error(tmp_path):
    """Seeded random flips, truncations, insertions and deletions anywhere in the file: the
    loader returns exactly what was written or raises CheckpointError; nothing else."""
    p = save_checkpoint(_payload(), tmp_path / "latest.pt")
    good, ref = p.read_bytes(), load_checkpoint(p)
    rng = np.random.default_rng(16)
    outcomes: dict[str, int] = {}
    for trial in range(150):
        kind, data = _mutate(good, rng)
        bad = tmp_path / "fuzz.pt"
        bad.write_bytes(data)
        try:
            got = load_checkpoint(bad)
        except CheckpointError as e:
            assert "weights_only" not in str(e)
            outcomes["refused"] = outcomes.get("refused", 0) + 1
            continue
        assert same_payload(got, ref), f"trial {trial} ({kind}) loaded different content"
        outcomes["identical"] = outcomes.get("identical", 0) + 1
    assert outcomes.get("refused", 0) > 100


def test_temp_files_of_an_interrupted_save_are_removed_by_the_next(tmp_path):
    torn = [tmp_path / ".latest.pt.abc123.tmp", tmp_path / ".latest.pt.4242.link"]
    for t in torn:
        t.write_bytes(b"half")
    keep = tmp_path / ".other.pt.x.tmp"
    keep.write_bytes(b"another file's")
    save_checkpoint(_payload(), tmp_path / "latest.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.pt.x.tmp", "latest.pt"]
