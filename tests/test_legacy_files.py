"""Files written by an earlier forcediff still load and act the same.

``tests/reference/legacy/`` froze (``make_fixtures.py``, run at the commit named in
``digests.json``) a ``.pt`` checkpoint and an export folder of a ``scale=test`` policy with
seeded weights: everything but the weights (two full ResNet-18s, too large to commit) — the
export's exact ``config.json`` and ``model.safetensors`` header bytes, the checkpoint's plain
entries — and the actions the policy read back from each file gave. The tests rebuild both files
from the seeded weights, check that they are byte for byte (export) and digest for digest
(checkpoint) what was written then, and load them with today's code.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from reference import cases
from reference.tolerances import ACTION_ATOL
from safetensors.torch import load_file

import forcediff
from forcediff.model.policy import DiffusionPolicy
from forcediff.workspace.checkpoint import payload_digest

LEGACY = Path(__file__).resolve().parent / "reference" / "legacy"
TENSOR_ENTRIES = ("model", "ema_model", "normalizer")
SAFETENSORS_DTYPES = {"F32": torch.float32, "I64": torch.int64, "BOOL": torch.bool}


@pytest.fixture(scope="module")
def digests() -> dict:
    return json.loads((LEGACY / "digests.json").read_text())


@pytest.fixture(scope="module")
def legacy_state() -> dict[str, torch.Tensor]:
    """The seeded weights of the legacy files: ``torch.manual_seed(0)``, the stored policy block,
    the frozen normaliser."""
    block = json.loads((LEGACY / "export_config.json").read_text())["policy"]
    kwargs = {k: v for k, v in block.items() if k != "_target_"}
    with cases.one_thread():
        torch.manual_seed(0)
        policy = DiffusionPolicy(**kwargs)
    policy.normalizer.load_state_dict(load_file(LEGACY.parent / "normalizer.safetensors"))
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


@pytest.fixture(scope="module")
def legacy_files(tmp_path_factory, legacy_state, digests) -> dict[str, Path]:
    """The legacy export folder and checkpoint, rebuilt and checked against the frozen digests."""
    out = tmp_path_factory.mktemp("legacy")
    header = (LEGACY / "export_header.json").read_bytes()
    entries = {k: v for k, v in json.loads(header).items() if k != "__metadata__"}
    chunks, offset = [], 0
    for name, e in sorted(entries.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        t = legacy_state[name]
        assert t.dtype == SAFETENSORS_DTYPES[e["dtype"]] and list(t.shape) == e["shape"], name
        assert offset == e["data_offsets"][0], name
        chunks.append(t.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        offset += len(chunks[-1])
    raw = b"".join([len(header).to_bytes(8, "little"), header, *chunks])
    assert hashlib.sha256(raw).hexdigest() == digests["model.safetensors"], \
        "the seeded weights differ from those of the legacy export"
    export = out / "export"
    export.mkdir()
    (export / "model.safetensors").write_bytes(raw)
    (export / "config.json").write_bytes((LEGACY / "export_config.json").read_bytes())
    plain = torch.load(LEGACY / "checkpoint_plain.pt", weights_only=True)
    payload = {**plain, "model": legacy_state, "ema_model": legacy_state,
               "normalizer": {k[len("normalizer."):]: v for k, v in legacy_state.items()
                              if k.startswith("normalizer.")}}
    assert payload_digest(payload) == digests["checkpoint_payload"] == plain["integrity"]["digest"]
    checkpoint = out / "latest.pt"
    torch.save(payload, checkpoint)
    return {"export": export, "checkpoint": checkpoint}


def _assert_same_actions(got: torch.Tensor, digests: dict) -> None:
    want = load_file(LEGACY / "actions.safetensors")["action"]
    assert got.shape == want.shape and got.dtype == want.dtype
    if digests["platform"] == cases.platform():          # where they were made: every bit
        assert torch.equal(got, want)
    else:
        assert torch.equal(got[..., -1], want[..., -1])  # gripper commands exactly
        torch.testing.assert_close(got, want, rtol=0.0, atol=ACTION_ATOL)


@pytest.mark.parametrize("kind", ["export", "checkpoint"])
def test_legacy_file_loads_and_gives_the_same_actions(legacy_files, digests, kind):
    """The export through ``DiffusionPolicy.from_pretrained``, the checkpoint through
    ``forcediff.load_policy``: the same actions, bit for bit where they were made."""
    path = legacy_files[kind]
    policy = DiffusionPolicy.from_pretrained(path) if kind == "export" else forcediff.load_policy(path)
    obs = cases.observations(load_file(LEGACY.parent / cases.INPUTS_FILE))
    with cases.one_thread():
        got = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    _assert_same_actions(got, digests)


def test_legacy_fixtures_are_small():
    assert sum(p.stat().st_size for p in LEGACY.iterdir() if p.is_file()) <= 300_000


def test_legacy_checkpoint_config_resumes_under_todays_config(tmp_path):
    """``resume=true`` of a run written by the earlier forcediff: its stored config and the one
    composed now from the same command differ in no key a resume refuses."""
    from conftest import compose_train_config

    import forcediff.workspace.config  # noqa: F401  (registers train_schema)
    from forcediff.workspace.resume import check_resumed_config

    plain = torch.load(LEGACY / "checkpoint_plain.pt", weights_only=True)
    stored = OmegaConf.to_container(OmegaConf.create(plain["config_yaml"]), resolve=False)
    overrides = ["+ablation=wrench_tactile", "scale=test", "task.dataset_path=data/legacy.zarr",
                 "run_dir=outputs/legacy", "resume=true"]
    now = OmegaConf.to_container(compose_train_config(overrides), resolve=True)
    changes = check_resumed_config(stored, now, "legacy checkpoint")   # raises on a refused key
    assert changes, "the typed config adds the policy's records (camera_init, tactile_init)"
    assert all(k.startswith("policy.") and old == "(absent)" and new in (None, False)
               for k, (old, new) in changes.items()), changes
