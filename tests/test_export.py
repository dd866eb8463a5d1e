"""The pickle-free export (config.json + model.safetensors): exact round trip, bf16 storage with
float32 buffers, other files kept, every changed or missing byte refused naming the folder, a
seeded fuzz of both files, and conversion of a .pt checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

import forcediff
from forcediff.model.export import CONFIG_FILE, WEIGHTS_FILE, read_export, save_policy
from forcediff.schema import OBS_KEYS
from forcediff.stored.targets import register_target
from forcediff.workspace.checkpoint import CheckpointError, same_payload, save_checkpoint
from forcediff.workspace.export import export_checkpoint, policy_source

MODS = {"wrench": False, "tactile": True}


@register_target
class Net(nn.Module):
    """A small registered policy: parameters, a float buffer and a bool buffer (like the
    normaliser's ``fitted``)."""

    def __init__(self, modalities, width: int = 6):
        super().__init__()
        self.modalities = dict(modalities)
        self.config = {"modalities": dict(modalities), "width": width}
        torch.manual_seed(width)
        self.a = nn.Linear(5, width)
        self.b = nn.Conv1d(width, 3, 3)
        self.register_buffer("scale", torch.linspace(0.1, 1.0, 7) / 3.0)
        self.register_buffer("fitted", torch.tensor(True))


def test_round_trip_is_exact_and_leaves_other_files(tmp_path):
    d = tmp_path / "exp"
    d.mkdir()
    (d / "README.md").write_text("model card")
    p = Net(MODS)
    env = {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True}
    save_policy(p, d, env=env, source={"epoch": 7})
    assert sorted(f.name for f in d.iterdir()) == ["README.md", CONFIG_FILE, WEIGHTS_FILE]
    q = forcediff.load_policy(d)
    assert isinstance(q, Net) and not q.training and q.modalities == MODS
    for k, v in p.state_dict().items():
        assert q.state_dict()[k].dtype == v.dtype and torch.equal(q.state_dict()[k], v), k
    cfg = json.loads((d / CONFIG_FILE).read_text())
    assert cfg["policy"] == {"_target_": f"{__name__}.Net", "modalities": MODS, "width": 6}
    assert cfg["dtype"] == "float32" and cfg["source"] == {"epoch": 7}
    src = policy_source(d)
    assert (src.kind, src.epoch, src.modalities) == ("export", 7, MODS)
    assert src.env == {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True}
    # the content id: equal for the same policy saved elsewhere, different for other weights
    assert src.content_id == policy_source(save_policy(p, tmp_path / "copy", env=env,
                                                       source={"epoch": 7})).content_id
    other = save_policy(Net(MODS, width=7), tmp_path / "other", env=env, source={"epoch": 7})
    assert src.content_id != policy_source(other).content_id
    # eval.py reads an export folder like a .pt: name from the masks, content id, its env
    from forcediff.stored.targets import StoredSpec
    from forcediff.workspace.evaluate import checkpoint_info, checkpoint_jobs, evaluation_env

    infos = [checkpoint_info(d)]
    (job,) = checkpoint_jobs([d], tmp_path / "eval", infos=infos)
    assert job.name == "tactile" and job.meta["checkpoint_id"] == src.content_id
    spec = evaluation_env(None, infos)
    assert isinstance(spec, StoredSpec) and spec.block == env


def test_bf16_storage_halves_parameters_keeps_buffers_float32(tmp_path):
    p = Net(MODS, width=64)
    full, half = save_policy(p, tmp_path / "f32"), save_policy(p, tmp_path / "bf16", dtype="bfloat16")
    st = read_export(half).state
    assert st["a.weight"].dtype == torch.bfloat16 and st["scale"].dtype == torch.float32
    assert st["fitted"].dtype == torch.bool
    assert (half / WEIGHTS_FILE).stat().st_size < 0.6 * (full / WEIGHTS_FILE).stat().st_size
    q = forcediff.load_policy(half)
    assert q.a.weight.dtype == torch.float32
    assert torch.equal(q.a.weight, p.a.weight.to(torch.bfloat16).float())
    assert torch.equal(q.scale, p.scale)            # normaliser-like buffers are not rounded
    with pytest.raises(ValueError, match="dtype"):
        save_policy(p, tmp_path / "x", dtype="float16")


def test_every_changed_or_missing_byte_is_refused_naming_the_folder(tmp_path):
    d = save_policy(Net(MODS), tmp_path / "exp")
    good = {f: (d / f).read_bytes() for f in (CONFIG_FILE, WEIGHTS_FILE)}
    other = save_policy(Net(MODS, width=7), tmp_path / "other")

    def edit_config(raw):
        cfg = json.loads(raw)
        cfg["policy"]["width"] = 6            # a hand edit that still builds
        cfg["source"] = {"epoch": 99}
        return json.dumps(cfg).encode()

    cases = {
        "config edited": (CONFIG_FILE, edit_config),
        "config not JSON": (CONFIG_FILE, lambda raw: raw[:-20]),
        "config empty": (CONFIG_FILE, lambda raw: b""),
        "weights flipped in a tensor": (WEIGHTS_FILE, lambda raw: raw[:-9] + bytes([raw[-9] ^ 1]) + raw[-8:]),
        "weights truncated": (WEIGHTS_FILE, lambda raw: raw[: len(raw) // 2]),
        "weights empty": (WEIGHTS_FILE, lambda raw: b""),
        "weights header flipped": (WEIGHTS_FILE, lambda raw: raw[:20] + bytes([raw[20] ^ 0x20]) + raw[21:]),
        "weights of another export": (WEIGHTS_FILE, lambda raw: (other / WEIGHTS_FILE).read_bytes()),
        "torn (new config, old weights)": (CONFIG_FILE, lambda raw: (other / CONFIG_FILE).read_bytes()),
    }
    for _name, (file, edit) in cases.items():
        (d / file).write_bytes(edit(good[file]))
        with pytest.raises(CheckpointError, match=f"exported policy {d}"):
            forcediff.load_policy(d)
        (d / file).write_bytes(good[file])
    for file in (CONFIG_FILE, WEIGHTS_FILE):
        (d / file).unlink()
        with pytest.raises(CheckpointError, match=f"{file} is missing"):
            read_export(d)
        (d / file).write_bytes(good[file])
    with pytest.raises(CheckpointError, match="does not exist"):
        read_export(tmp_path / "nowhere")
    assert forcediff.load_policy(d).config["width"] == 6


def test_fuzz_both_files_every_outcome_is_identical_or_a_checkpoint_error(tmp_path):
    from test_checkpoint import _mutate

    d = save_policy(Net(MODS), tmp_path / "exp", dtype="bfloat16")
    ref = read_export(d)
    good = {f: (d / f).read_bytes() for f in (CONFIG_FILE, WEIGHTS_FILE)}
    rng = np.random.default_rng(17)
    refused = 0
    for trial in range(150):
        file = (CONFIG_FILE, WEIGHTS_FILE)[trial % 2]
        kind, data = _mutate(good[file], rng)
        (d / file).write_bytes(data)
        try:
            got = read_export(d)
        except CheckpointError:
            refused += 1
        else:
            assert same_payload(got.config, ref.config) and same_payload(got.state, ref.state), (trial, kind)
        (d / file).write_bytes(good[file])
    assert refused > 100


def test_a_training_checkpoint_converts_to_an_export(tmp_path):
    p, ema = Net(MODS), Net(MODS, width=6)
    with torch.no_grad():
        ema.a.weight.add_(1.0)
    ck = save_checkpoint({"config_yaml": f"policy:\n  _target_: {__name__}.Net\n  width: 6\n"
                                         "  modalities: {wrench: false, tactile: true}\n"
                                         "task:\n  env: {_target_: forcediff.sim.env.CabinetEnv}\n",
                          "modalities": MODS, "model": p.state_dict(), "ema_model": ema.state_dict(),
                          "shapes": {}, "progress": {"epoch": 3, "global_step": 30, "best_val_loss": 0.5},
                          "metrics": {"val_loss": 0.5}}, tmp_path / "latest.pt")
    d = export_checkpoint(ck, tmp_path / "exp")
    q = forcediff.load_policy(d)
    assert torch.equal(q.a.weight, ema.a.weight)             # the EMA weights, as eval uses them
    src = policy_source(d)
    assert src.epoch == 3 and src.env == {"_target_": "forcediff.sim.env.CabinetEnv"}
    stored = json.loads((d / CONFIG_FILE).read_text())["source"]["checkpoint_id"]
    assert stored == policy_source(ck).content_id


def _tiny_policy(**kw):
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    p = DiffusionPolicy({"wrench": True, "tactile": True}, down_dims=[32, 64], crop_size=[64, 64],
                        prediction_type="sample", **kw)
    p.set_normalizer(Normalizer().fit(synthetic_episode(64, seed=0)))
    return p.eval()


def _normalised_chunk(policy, obs):
    """The sampled chunk in normalised action units (encoders and U-Net, same noise)."""
    with torch.no_grad():
        cond = policy.obs_encoder(policy.normalize_obs(obs))
    return policy.conditional_sample(cond, torch.Generator().manual_seed(0))


INT8_CHUNK_TOL = 0.06
"""int8 storage (encoders and U-Net): largest |Δ| of a reloaded tiny policy's chunk against the
fp32 one, normalised action units (the actions span [-1, 1]); measured 0.041 (random weights,
x_0 prediction; the trained scale=desk policy: 0.028)."""


def test_int8_storage_one_byte_per_weight_close_actions_keeps_the_integers(tmp_path):
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.export import SCALE_SUFFIX, int8_weights
    from forcediff.model.quant import Int8Matrix, quantize_module_weight

    p = _tiny_policy()
    d = save_policy(p, tmp_path / "int8", dtype="int8")
    cfg = json.loads((d / CONFIG_FILE).read_text())
    layers = int8_weights(p)
    assert cfg["dtype"] == "int8" and cfg["quantization"]["layers"] == len(layers) > 40
    st = read_export(d).state
    n_int8 = sum(v.numel() for v in st.values() if v.dtype == torch.int8)
    n_params = sum(v.numel() for v in p.parameters())
    assert n_int8 > 0.97 * n_params                                 # nearly every parameter
    size = (d / WEIGHTS_FILE).stat().st_size
    assert size < 1.1 * n_params                                    # ≈ 1 byte per weight
    for k, m in layers.items():                                     # exactly the quantiser's values
        q, s = quantize_module_weight(m)
        assert torch.equal(st[k], q) and torch.equal(st[k + SCALE_SUFFIX], s), k
    assert st["unet.final.0.1.weight"].dtype == torch.float32      # a GroupNorm stays float32
    assert st["normalizer.action_scale"].dtype == torch.float32    # normaliser buffers too
    ep = synthetic_episode(8, seed=1)
    obs = {k: torch.from_numpy(ep[k][None, :2]) for k in OBS_KEYS}
    q = forcediff.load_policy(d)
    assert q.unet.final[1].weight.dtype == torch.float32
    ref, got = _normalised_chunk(p, obs), _normalised_chunk(q, obs)
    assert 0 < (got - ref).abs().max() < INT8_CHUNK_TOL
    # a policy running int8 inference computes with the stored integers, not re-quantised ones
    p8 = _tiny_policy(inference_dtype="int8")
    d8 = save_policy(p8, tmp_path / "int8_run", dtype="int8")
    q8 = forcediff.load_policy(d8)
    conv = q8.unet.down[0][0].block1[0]
    assert isinstance(conv._cache, Int8Matrix)                      # seeded at load, before any call
    assert torch.equal(conv._cache.q[:, :conv._cache.k], st["unet.down.0.0.block1.0.weight"].flatten(1))
    seeded = _normalised_chunk(q8, obs)
    q8.release_inference_cache()                                    # re-quantised from the float32 weights
    assert torch.equal(_normalised_chunk(q8, obs), seeded)
    assert (seeded - ref).abs().max() < 2 * INT8_CHUNK_TOL


def test_int8_storage_tampering_and_inconsistent_tensors_are_refused(tmp_path):
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    from forcediff.model.export import SCALE_SUFFIX
    from forcediff.workspace.checkpoint import payload_digest

    d = save_policy(Net(MODS, width=64), tmp_path / "int8", dtype="int8")
    raw = (d / WEIGHTS_FILE).read_bytes()
    header = json.loads(raw[8:8 + int.from_bytes(raw[:8], "little")])
    start = 8 + int.from_bytes(raw[:8], "little")
    for key in ("a.weight", "a.weight" + SCALE_SUFFIX):             # a flipped bit in the ints or a scale
        off = start + header[key]["data_offsets"][0]
        (d / WEIGHTS_FILE).write_bytes(raw[:off] + bytes([raw[off] ^ 1]) + raw[off + 1:])
        with pytest.raises(CheckpointError, match="tensor digest differs"):
            forcediff.load_policy(d)
    # consistent digests but a weight without its scale: refused, never loaded as raw integers
    st = st_load(raw)
    del st["b.weight" + SCALE_SUFFIX]
    meta = dict(header["__metadata__"])
    meta["tensors_sha256"] = payload_digest(st)
    (d / WEIGHTS_FILE).write_bytes(st_save(st, metadata=meta))
    with pytest.raises(CheckpointError, match="has no scale"):
        forcediff.load_policy(d)
    (d / WEIGHTS_FILE).write_bytes(raw)
    assert torch.allclose(forcediff.load_policy(d).a.weight, Net(MODS, width=64).a.weight, atol=0.01)
