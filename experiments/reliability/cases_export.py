"""Policy export: `forcediff.save_policy(policy, DIR)` writes `config.json` + `model.safetensors`
(no pickle anywhere; the safetensors header holds SHA-256 digests of the exact `config.json`
bytes and of the tensors). `forcediff.load_policy(DIR)` and `eval.py checkpoint=DIR` read it.
*Refused cleanly*: `CheckpointError` naming the folder (and the file) for any changed, missing,
torn or foreign byte; *data lost*: a policy with other weights or another config loaded
without an error."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _policy_files import MODS, CasePolicy, same_export, workdir, write_export, xor  # noqa: E402

CLASS_NAME = "policy export"


def _edit_case(file: str, edit, other: bool = False):
    """``edit(raw)`` (``edit(raw, other_export)`` with ``other``) replaces ``file``'s bytes."""
    def run() -> str:
        from forcediff.model.export import read_export
        from forcediff.workspace.checkpoint import CheckpointError

        d = workdir()
        ex = write_export(d / "exp")
        ref = read_export(ex)
        raw = (ex / file).read_bytes()
        (ex / file).write_bytes(edit(raw, write_export(d / "other", width=9)) if other else edit(raw))
        try:
            got = read_export(ex)
        except CheckpointError as e:
            return "fine" if str(ex) in str(e) else "lost"
        return "fine" if same_export(got, ref) else "lost"    # a byte nothing depends on
    return run


def _edited_config(raw: bytes) -> bytes:
    cfg = json.loads(raw)
    cfg["policy"]["width"] = 9
    return json.dumps(cfg).encode()


def _missing(name: str):
    def run() -> str:
        from forcediff.model.export import read_export
        from forcediff.workspace.checkpoint import CheckpointError

        ex = write_export(workdir() / "exp")
        (ex / name).unlink()
        try:
            read_export(ex)
        except CheckpointError as e:
            return "fine" if name in str(e) else "lost"
        return "lost"
    return run


def _round_trip(dtype: str):
    def run() -> str:
        import torch

        import forcediff

        p = CasePolicy(MODS)
        q = forcediff.load_policy(forcediff.save_policy(p, workdir() / "exp", dtype=dtype))
        exact = all(torch.equal(q.state_dict()[k], v if dtype == "float32" or not v.is_floating_point()
                                or k == "scale" else v.to(torch.bfloat16).to(v.dtype))
                    for k, v in p.state_dict().items())
        return "fine" if exact and q.modalities == MODS else "lost"
    return run


def _other_files_kept() -> str:
    import forcediff

    d = workdir() / "exp"
    d.mkdir()
    (d / "README.md").write_text("model card")
    forcediff.save_policy(CasePolicy(MODS), d)
    return "fine" if (d / "README.md").read_text() == "model card" else "lost"


def cases():
    from forcediff.model.export import CONFIG_FILE as C
    from forcediff.model.export import WEIGHTS_FILE as W

    return [
        ("float32 round trip is exact", _round_trip("float32")),
        ("bfloat16 round trip (buffers stay float32)", _round_trip("bfloat16")),
        ("other files in the folder are kept", _other_files_kept),
        ("config.json hand-edited", _edit_case(C, _edited_config)),
        ("config.json truncated", _edit_case(C, lambda raw: raw[:-30])),
        ("config.json empty", _edit_case(C, lambda raw: b"")),
        ("config.json of another export (torn)", _edit_case(C, lambda raw, o: (o / C).read_bytes(), True)),
        ("model.safetensors: 64 bytes flipped in a tensor",
         _edit_case(W, lambda raw: xor(raw, len(raw) - 100, 64))),
        ("model.safetensors: 1 bit flipped in a tensor",
         _edit_case(W, lambda raw: xor(raw, len(raw) - 5, 1, 0x01))),
        ("model.safetensors: a tensor name flipped in the header",
         _edit_case(W, lambda raw: xor(raw, raw.index(b'"net.weight"') + 2, 1, 0x01))),
        ("model.safetensors: a digest flipped in the header",
         _edit_case(W, lambda raw: xor(raw, raw.index(b'"tensors_sha256":"') + 20, 1, 0x01))),
        ("model.safetensors: header length flipped", _edit_case(W, lambda raw: xor(raw, 0, 1, 0x10))),
        ("model.safetensors truncated", _edit_case(W, lambda raw: raw[: len(raw) // 2])),
        ("model.safetensors empty", _edit_case(W, lambda raw: b"")),
        ("model.safetensors of another export", _edit_case(W, lambda raw, o: (o / W).read_bytes(), True)),
        ("model.safetensors is a pickle", _edit_case(W, lambda raw: __import__("pickle").dumps({"w": 1}))),
        ("config.json missing", _missing(C)),
        ("model.safetensors missing", _missing(W)),
    ]
