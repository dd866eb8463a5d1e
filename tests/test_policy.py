"""DiffusionPolicy: raw-schema I/O, modality masks (all four ablations), errors, config round trip, bf16."""

import dataclasses

import numpy as np
import pytest
import torch

from forcediff.data.normalizer import Normalizer
from forcediff.data.synthetic import synthetic_episode
from forcediff.modalities import ABLATIONS, combine
from forcediff.model.policy import DiffusionPolicy, make_policy
from forcediff.schema import GRASP_PRESSURE_KPA, OBS_KEYS, SchemaError
from forcediff.tactile import tactile_image

TINY = dict(down_dims=[16, 32], crop_size=[64, 64])


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(64, seed=3)


@pytest.fixture(scope="module")
def normalizer(episode):
    return Normalizer().fit(episode)


def obs_batch(ep, b=2, start=0):
    return {k: torch.stack([torch.from_numpy(ep[k][start + i:start + i + 2]) for i in range(b)])
            for k in OBS_KEYS}


def train_batch(ep, b=2, start=0):
    out = obs_batch(ep, b, start)
    out["action"] = torch.stack([torch.from_numpy(ep["action"][start + i:start + i + 16]) for i in range(b)])
    return out


@pytest.fixture(scope="module")
def policies(normalizer):
    """One tiny policy per ablation, all with the same weights."""
    torch.manual_seed(0)
    out = {}
    for name, mods in ABLATIONS.items():
        p = DiffusionPolicy(mods, **TINY)
        p.set_normalizer(normalizer)
        if out:
            p.load_state_dict(next(iter(out.values())).state_dict())
        out[name] = p.eval()
    return out


def act(policy, obs, seed=0):
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_hidden_modality_changes_nothing_visible_modality_changes_actions(policies, episode, name):
    policy, mods = policies[name], ABLATIONS[name]
    obs = obs_batch(episode)
    base = act(policy, obs)
    for key in ("wrench", "tactile"):
        changed = dict(obs)
        g = torch.Generator().manual_seed(1)
        changed[key] = obs[key] + 3.0 * torch.randn(obs[key].shape, generator=g)
        out = act(policy, changed)
        if mods[key]:
            assert not torch.equal(out, base), f"{name}: visible {key} did not change the actions"
        else:
            assert torch.equal(out, base), f"{name}: hidden {key} changed the actions"
    # a visible modality the policy always sees: the camera
    cam = dict(obs)
    cam["camera"] = torch.flip(obs["camera"], dims=[2])
    assert not torch.equal(act(policy, cam), base)


@pytest.mark.parametrize("name", ["baseline", "wrench_tactile"])
def test_masks_apply_in_training_loss_too(policies, episode, name):
    policy, mods = policies[name], ABLATIONS[name]
    batch = train_batch(episode)
    changed = dict(batch)
    changed["wrench"] = batch["wrench"] + 5.0
    changed["tactile"] = batch["tactile"] - 2.0
    torch.manual_seed(5)
    a = policy.compute_loss(batch)
    torch.manual_seed(5)
    b = policy.compute_loss(changed)
    assert torch.equal(a, b) != (mods["wrench"] or mods["tactile"])


def test_predict_action_shape_quaternion_gripper_and_determinism(policies, episode):
    policy = policies["wrench_tactile"]
    obs = obs_batch(episode, b=3)
    a = act(policy, obs, seed=4)
    assert a.shape == (3, 8, 8) and a.dtype == torch.float32
    q = a[..., 3:7]
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(3, 8), rtol=0, atol=1e-5)
    assert (q[..., 3] >= 0).all()                          # canonical hemisphere (q · home >= 0)
    assert set(a[..., 7].unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(a, act(policy, obs, seed=4))
    assert not torch.equal(a, act(policy, obs, seed=5))


def test_executed_chunk_starts_at_current_step(policies, episode, monkeypatch):
    policy = policies["wrench_tactile"]
    seq = torch.zeros(1, 16, 8)
    seq[0, :, 0] = torch.linspace(-1, 1, 16)                # x encodes the horizon index
    seq[0, :, 6] = 1.0
    monkeypatch.setattr(policy, "conditional_sample", lambda cond, generator=None: seq.clone())
    a = act(policy, obs_batch(episode, b=1))
    x = policy.normalizer.unnormalize("action", seq)[0, :, 0]
    torch.testing.assert_close(a[0, :, 0], x[1:9])          # indices n_obs_steps - 1 ... + 7


def test_policy_derives_tactile_image_and_binary_pressure(policies, episode):
    policy = policies["wrench_tactile"]
    obs = obs_batch(episode, b=1)
    obs["pressure"] = torch.tensor([[[GRASP_PRESSURE_KPA - 0.5], [GRASP_PRESSURE_KPA + 0.5]]])
    n = policy.normalize_obs(obs)
    img = tactile_image(obs["tactile"].numpy())                      # numpy oracle, (1, 2, 20, 5, 3)
    expect = torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(0, 1, 4, 2, 3)
    torch.testing.assert_close(n["tactile"], expect)
    assert n["pressure"].flatten().tolist() == [1.0, -1.0]
    torch.testing.assert_close(n["camera"], obs["camera"].permute(0, 1, 4, 2, 3).float() / 255.0)


def test_bad_inputs_name_the_key(policies, episode):
    policy = policies["baseline"]
    obs = obs_batch(episode)
    with pytest.raises(SchemaError, match="'wrench'"):
        policy.predict_action({k: v for k, v in obs.items() if k != "wrench"})
    with pytest.raises(SchemaError, match="key 'tactile': shape"):
        policy.predict_action({**obs, "tactile": obs["tactile"][:, :, :1]})
    with pytest.raises(SchemaError, match="key 'camera': dtype"):
        policy.predict_action({**obs, "camera": obs["camera"].float()})
    with pytest.raises(SchemaError, match="key 'tcp_pose': shape"):
        policy.predict_action({**obs, "tcp_pose": obs["tcp_pose"][:, :1]})
    with pytest.raises(SchemaError, match="'action'"):
        policy.compute_loss(obs)


def test_config_validation_names_the_argument():
    with pytest.raises(ValueError, match="n_action_steps"):
        DiffusionPolicy(ABLATIONS["wrench"], n_action_steps=16, **TINY)
    with pytest.raises(ValueError, match="modalities"):
        DiffusionPolicy({"wrench": True}, **TINY)
    with pytest.raises(ValueError, match="crop_size"):
        DiffusionPolicy(ABLATIONS["wrench"], down_dims=[16, 32], crop_size=[130, 130])
    with pytest.raises(ValueError, match="inference_dtype"):
        DiffusionPolicy(ABLATIONS["wrench"], inference_dtype="fp8", **TINY)


def test_state_dict_and_config_rebuild_the_same_policy_via_hydra(policies, episode):
    from hydra.utils import instantiate

    policy = policies["tactile"]
    cfg = dataclasses.asdict(policy.config)           # the stored block: _target_ and every field
    assert cfg["_target_"] == "forcediff.model.policy.DiffusionPolicy"
    assert cfg["modalities"] == ABLATIONS["tactile"] and cfg["down_dims"] == [16, 32]
    rebuilt = instantiate(cfg, _convert_="all")
    rebuilt.load_state_dict(policy.state_dict(), strict=True)      # normaliser travels in it
    rebuilt.eval()
    assert bool(rebuilt.normalizer.fitted)
    obs = obs_batch(episode)
    assert torch.equal(act(rebuilt, obs), act(policy, obs))


BF16_UNIT_ROUNDOFF = 2.0 ** -8
"""bf16 keeps 8 significant bits: rounding to it changes a value by at most 2^-8 of itself."""
BF16_ROUNDINGS_PER_OP = 3
"""A bf16 convolution or matmul rounds its weights, its input activations and its output to
bf16, where the reference below rounds only the weights (and the condition once)."""


def test_bf16_inference_stays_close_to_fp32_on_the_same_noise(normalizer, episode):
    """The bound comes from bf16's precision, measured on this policy instead of guessed: a
    reference runs the same sampler in fp32 arithmetic on bf16-rounded weights and a
    bf16-rounded condition (one rounding of relative size <= 2^-8 per value: the error bf16
    storage alone causes, whatever the CPU). Native bf16 inference rounds three times per
    operation (weights, inputs, output), so with errors adding up linearly its deviation from
    fp32 stays within 3x the reference's, on a CPU with emulated bf16 (AVX2) as on one with
    native bf16 kernels (AVX-512 BF16 / AMX, whose fp32 accumulation differs in rounding
    order only). A wrong weight or a skipped step is an O(1) deviation, far outside."""
    import copy

    torch.manual_seed(1)
    policy = make_policy("small", ABLATIONS["wrench_tactile"], crop_size=[96, 96])
    policy.set_normalizer(normalizer)
    policy.eval()
    obs = obs_batch(episode)
    policy.set_inference_dtype("float32")
    with torch.no_grad():
        n32 = policy.normalize_obs(obs)
        cond32 = policy.obs_encoder(n32)
        x32 = policy.conditional_sample(cond32, torch.Generator().manual_seed(0))
        ref = copy.deepcopy(policy)
        for p in ref.parameters():
            p.copy_(p.to(torch.bfloat16).float())
        cond_ref = ref.obs_encoder(n32).to(torch.bfloat16).float()
        x_ref = ref.conditional_sample(cond_ref, torch.Generator().manual_seed(0))
        policy.set_inference_dtype("bfloat16")
        with torch.autocast("cpu", dtype=torch.bfloat16):
            cond16 = policy.obs_encoder(n32).float()
        x16 = policy.conditional_sample(cond16, torch.Generator().manual_seed(0))
    storage = (x_ref - x32).abs()
    # the reference itself is bf16-sized: at most one bf16 ulp at 1.0 (2 x 2^-8) per denoising step
    assert 0 < storage.max() <= policy.num_inference_steps * 2 * BF16_UNIT_ROUNDOFF
    err = (x16 - x32).abs()
    assert err.max() <= BF16_ROUNDINGS_PER_OP * storage.max()
    assert err.mean() <= BF16_ROUNDINGS_PER_OP * storage.mean()
    a16 = act(policy, obs)
    assert a16.shape == (2, 8, 8) and torch.isfinite(a16).all()


def test_ddpm_sampler_option(normalizer, episode):
    torch.manual_seed(2)
    policy = DiffusionPolicy(ABLATIONS["wrench"], scheduler="ddpm", num_inference_steps=20, **TINY)
    policy.set_normalizer(normalizer)
    policy.eval()
    obs = obs_batch(episode, b=1)
    a = act(policy, obs)
    assert a.shape == (1, 8, 8) and torch.equal(a, act(policy, obs))


def _compiled_pair(normalizer, **compile_kwargs):
    torch.manual_seed(5)
    eager = DiffusionPolicy(ABLATIONS["wrench_tactile"], inference_dtype="bfloat16", **TINY)
    eager.set_normalizer(normalizer)
    compiled = DiffusionPolicy(ABLATIONS["wrench_tactile"], inference_dtype="bfloat16", **TINY)
    compiled.load_state_dict(eager.state_dict())
    keys = list(compiled.state_dict())
    compiled.compile_networks(**compile_kwargs)
    assert compiled.compiled and list(compiled.state_dict()) == keys    # checkpoints unchanged
    return eager.eval(), compiled.eval()


def test_compiled_networks_trace_without_graph_breaks_and_match_eager(normalizer, episode):
    torch._dynamo.reset()
    # backend="eager" traces with dynamo (fullgraph: any graph break is an error) without inductor
    eager, compiled = _compiled_pair(normalizer, backend="eager", fullgraph=True)
    obs = obs_batch(episode)
    assert torch.equal(act(compiled, obs), act(eager, obs))           # bf16 inference path
    batch = train_batch(episode)
    for p in (eager, compiled):
        p.train()
    torch.manual_seed(9)
    loss_e = eager.compute_loss(batch)
    torch.manual_seed(9)
    loss_c = compiled.compute_loss(batch)
    loss_c.backward()
    torch.testing.assert_close(loss_c, loss_e, rtol=1e-6, atol=1e-6)
    assert compiled.unet.final[1].weight.grad is not None
    with torch.no_grad():                       # an update is seen by the compiled sampler
        compiled.unet.final[1].weight.add_(0.5)
        eager.unet.final[1].weight.add_(0.5)
    compiled.eval(), eager.eval()
    assert torch.equal(act(compiled, obs), act(eager, obs))


@pytest.mark.slow
def test_inductor_compiled_policy_matches_eager(normalizer, episode):
    torch._dynamo.reset()
    eager, compiled = _compiled_pair(normalizer)
    obs = obs_batch(episode)
    a, b = act(eager, obs), act(compiled, obs)
    # fused kernels reorder bf16 arithmetic: close, not bit-equal
    torch.testing.assert_close(b[..., :7], a[..., :7], rtol=0.0, atol=0.05)


def test_relative_action_position_adds_back_the_current_tcp_position(episode):
    """action_position=relative: the target is the commanded position minus the TCP position at
    the current (last observed) step; predict_action adds exactly that position back, and the
    loss sees the relative target."""
    from forcediff.workspace.training_data import normalizer_source

    torch.manual_seed(0)
    policy = DiffusionPolicy(ABLATIONS["wrench_tactile"], action_position="relative", **TINY).eval()
    batch = train_batch(episode, b=2, start=5)
    target = policy.action_target(batch["action"], batch["tcp_pose"])
    cur = batch["tcp_pose"][:, 1, :3]                       # n_obs_steps - 1 = the current step
    torch.testing.assert_close(target[..., :3], batch["action"][..., :3] - cur[:, None])
    assert torch.equal(target[..., 3:], batch["action"][..., 3:])
    torch.testing.assert_close(policy.action_from_target(target, batch["tcp_pose"]), batch["action"])

    # the normaliser is fitted on the relative targets of every window (brute-force oracle)
    class Buf(dict):
        def get_episode(self, i, keys):
            return {k: self[k] for k in keys}
    src = normalizer_source(Buf({k: episode[k] for k in ("tcp_pose", "wrench", "action")}), [0], policy)
    n, rel = len(episode["action"]), []
    for t0 in range(-1, n - 16 + 7 + 1):                    # the sampler's padded windows
        idx = np.clip(np.arange(t0, t0 + 16), 0, n - 1)
        rel.append(episode["action"][idx, :3] - episode["tcp_pose"][idx[1], :3])
    rel = np.concatenate(rel)
    np.testing.assert_allclose(src["action"][:, :3].min(0), rel.min(0), atol=1e-6)
    np.testing.assert_allclose(src["action"][:, :3].max(0), rel.max(0), atol=1e-6)
    policy.set_normalizer(Normalizer().fit(src))

    seq = torch.zeros(1, 16, 8)
    seq[0, :, 6] = 1.0
    obs = obs_batch(episode, b=1, start=7)
    policy.conditional_sample = lambda cond, generator=None: seq.clone()
    a = policy.predict_action(obs)
    want = policy.normalizer.unnormalize("action", seq)[0, 1:9, :3] + obs["tcp_pose"][0, 1, :3]
    torch.testing.assert_close(a[0, :, :3], want)
    with pytest.raises(ValueError, match="action_position"):
        DiffusionPolicy(ABLATIONS["baseline"], action_position="delta", **TINY)


def test_relative_xy_keeps_the_height_absolute(episode):
    """action_position=relative_xy: x, y minus the current TCP's, z and the rest as commanded;
    the inverse restores the actions exactly."""
    policy = DiffusionPolicy(ABLATIONS["wrench_tactile"], action_position="relative_xy", **TINY).eval()
    batch = train_batch(episode, b=2, start=5)
    target = policy.action_target(batch["action"], batch["tcp_pose"])
    cur = batch["tcp_pose"][:, 1, :2]
    torch.testing.assert_close(target[..., :2], batch["action"][..., :2] - cur[:, None])
    assert torch.equal(target[..., 2:], batch["action"][..., 2:])
    torch.testing.assert_close(policy.action_from_target(target, batch["tcp_pose"]), batch["action"])


@pytest.mark.parametrize("key, index, value", [
    ("wrench", (0, 1, 0), float("nan")),
    ("wrench", (0, 1, 2), 1e6),            # a huge force: no sensor reads that
    ("tcp_pose", (1, 0, 3), float("nan")),
    ("pressure", (0, 0, 0), float("inf")),
    ("tactile", (1, 1, 0, 5, 2), float("nan")),
])
def test_impossible_visible_input_is_refused_naming_the_key(policies, episode, key, index, value):
    obs = obs_batch(episode)
    obs[key] = obs[key].clone()
    obs[key][index] = value
    with pytest.raises(SchemaError, match=f"visible input '{key}'"):
        act(policies["wrench_tactile"], obs)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e30])
def test_hidden_inputs_may_hold_anything_and_never_reach_the_actions(policies, episode, bad):
    """Hidden modalities are replaced, not multiplied by zero (0 x NaN is NaN)."""
    obs = obs_batch(episode)
    want = act(policies["baseline"], obs)
    junk = {**obs, **{k: torch.full_like(obs[k], bad) for k in ("wrench", "tactile")}}
    got = act(policies["baseline"], junk)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with pytest.raises(SchemaError, match="visible input 'wrench'"):
        act(policies["wrench"], junk)  # the same wrench where it is visible


def test_a_mask_chosen_at_evaluation_time_hides_more_never_less(policies, episode):
    """The full policy with tactile hidden at evaluation acts exactly as the policy built
    without tactile (same weights); an evaluation mask cannot show what training hid."""
    full, wrench_only = policies["wrench_tactile"], policies["wrench"]
    obs = obs_batch(episode)
    try:
        full.set_eval_modalities(ABLATIONS["wrench"])
        assert full.visible_keys == wrench_only.visible_keys
        torch.testing.assert_close(act(full, obs), act(wrench_only, obs), rtol=0, atol=0)
        full.set_eval_modalities(None)
        assert not torch.equal(act(full, obs), act(wrench_only, obs))
    finally:
        full.set_eval_modalities(None)
    assert combine(ABLATIONS["wrench"], ABLATIONS["wrench_tactile"]) == ABLATIONS["wrench"]
    assert combine(ABLATIONS["tactile"], ABLATIONS["wrench"]) == ABLATIONS["baseline"]
    with pytest.raises(ValueError, match="modalities.tactile must be a bool"):
        combine(ABLATIONS["tactile"], {"wrench": True, "tactile": 1})
