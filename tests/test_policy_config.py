"""The one typed policy config (DiffusionPolicyConfig): Hydra's schema of the ``policy`` group,
checked when the config is composed (one line naming a wrong key or type), what the policy is
built from, what a checkpoint or export stores, and how a stored block is read back."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from conftest import compose_train_config
from omegaconf import OmegaConf
from test_cli_hydra_errors import _in_process

import forcediff.workspace.config  # noqa: F401  (registers train_schema and the policy schema)
from forcediff.model.export import CheckpointError, policy_block, rebuild_policy
from forcediff.model.policy import DiffusionPolicy
from forcediff.model.policy_config import AuxTargetConfig, DiffusionPolicyConfig, PolicyConfigError
from forcediff.workspace.checkpoint import build_policy
from forcediff.workspace.config import ConfigError, validate_config

MODS = {"wrench": True, "tactile": False}
TINY = dict(down_dims=[16, 32], crop_size=[32, 32])


@pytest.mark.parametrize("args, want", [
    (["policy.horizn=16"], "has no setting 'policy.horizn' (did you mean policy.horizon?)"),
    (["policy.horizon=abc"],
     "error: policy.horizon=abc: Value 'abc' of type 'str' could not be converted to Integer"),
    (["policy.aux_target.weigth=1"],
     "has no setting 'policy.aux_target.weigth' (did you mean policy.aux_target.weight?)"),
    (["policy.camera_pretrained=1.5"], "error: policy.camera_pretrained=1.5: Value '1.5'"),
    (["policy.down_dims=[16,x]"], "error: policy.down_dims=[16,x]: Value 'x' of type 'str'"),
])
def test_a_wrong_policy_key_or_type_is_one_line_at_composition(monkeypatch, capsys, args, want):
    line = _in_process(monkeypatch, capsys, "train", ["+ablation=wrench", *args])
    assert want in line, line


def test_an_impossible_policy_value_fails_validation_naming_the_key():
    cfg = compose_train_config(["+ablation=wrench", "scale=test", "policy.n_action_steps=16"])
    with pytest.raises(ConfigError,
                       match=r"policy\.n_action_steps=16 must be <= horizon - n_obs_steps \+ 1 = 15"):
        validate_config(cfg)
    cfg = compose_train_config(["+ablation=wrench", "scale=test", "policy.aux_target.hidden=0"])
    with pytest.raises(ConfigError, match=r"policy\.aux_target: need weight >= 0, scale > 0 and hidden >= 1"):
        validate_config(cfg)


def test_composed_policy_block_is_the_dataclass():
    cfg = compose_train_config(["+ablation=wrench", "scale=test"])
    assert OmegaConf.get_type(cfg.policy) is DiffusionPolicyConfig
    c = validate_config(cfg)
    assert isinstance(c.policy, DiffusionPolicyConfig) and isinstance(c.policy.aux_target, AuxTargetConfig)
    assert c.policy.modalities == MODS and c.policy.down_dims == [16, 32] and c.policy.crop_size == [32, 32]
    assert not c.policy.aux_target.enabled and c.policy.camera_init is None
    dropout = validate_config(compose_train_config(["+ablation=dropout", "scale=test"]))
    assert dropout.policy.mask_input is True


def test_the_policy_is_built_from_the_config_and_stores_it_as_asdict():
    cfg = compose_train_config(["+ablation=wrench", "scale=test"])
    torch.manual_seed(0)
    policy = build_policy(cfg.policy, MODS)
    assert isinstance(policy, DiffusionPolicy) and isinstance(policy.config, DiffusionPolicyConfig)
    assert policy.config == validate_config(cfg).policy        # the records are None (random init)
    block = policy_block(policy)
    assert block == dataclasses.asdict(policy.config)
    assert block["_target_"] == "forcediff.model.policy.DiffusionPolicy"
    assert block["aux_target"] == dataclasses.asdict(AuxTargetConfig())
    torch.manual_seed(0)
    again = DiffusionPolicy(DiffusionPolicyConfig.from_dict(block))
    assert again.config == policy.config
    for (k, a), (k2, b) in zip(policy.state_dict().items(), again.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k


def test_keyword_construction_is_the_same_config():
    a = DiffusionPolicyConfig(MODS, down_dims=(16, 32), crop_size=(32, 32), ddim_eta=0)
    assert a.down_dims == [16, 32] and a.ddim_eta == 0.0 and isinstance(a.ddim_eta, float)
    assert dataclasses.replace(a, horizon=32).horizon == 32
    with pytest.raises(PolicyConfigError, match=r"policy.horizon: expected int, got '16'"):
        DiffusionPolicyConfig(MODS, horizon="16")
    with pytest.raises(PolicyConfigError, match=r"policy.lowdim_mlp"):
        DiffusionPolicyConfig(MODS, lowdim_mlp=[64, "x"])
    with pytest.raises(PolicyConfigError, match=r"policy.clip_sample: expected bool, got 1"):
        DiffusionPolicyConfig(MODS, clip_sample=1)
    with pytest.raises(ValueError, match="modalities"):
        DiffusionPolicyConfig({"wrench": True})
    with pytest.raises(TypeError, match="horizn"):
        DiffusionPolicy(MODS, horizn=16)


def test_a_stored_block_of_an_earlier_forcediff_fills_the_new_keys_with_defaults():
    old = {"_target_": "forcediff.model.policy.DiffusionPolicy", "modalities": MODS, **TINY,
           "aux_target": None}                       # no frozen_crops, mask_input, camera_init, ...
    c = DiffusionPolicyConfig.from_dict(old)
    assert c.frozen_crops == 1 and c.mask_input is False and c.aux_target is None
    assert DiffusionPolicyConfig.from_dict({**old, "aux_target": {"enabled": True}}).aux_target == \
        AuxTargetConfig(enabled=True)


@pytest.mark.parametrize("change, want", [
    ({"horizn": 16}, "policy: unknown key 'horizn' (did you mean 'horizon'?)"),
    ({"horizon": "16"}, "policy.horizon: expected int, got '16'"),
    ({"aux_target": {"weigth": 1}}, "policy.aux_target: unknown key(s) ['weigth']"),
    ({"ddim_eta": 2.0}, "policy.ddim_eta=2.0 must be a finite number in [0, 1]"),
])
def test_a_bad_stored_block_is_one_checkpoint_error_naming_the_key(change, want):
    block = {"_target_": "forcediff.model.policy.DiffusionPolicy", "modalities": MODS, **TINY, **change}
    with pytest.raises(CheckpointError) as e:
        rebuild_policy(block, MODS, {}, "runs/a/latest.pt")      # refused before anything is built
    msg = str(e.value)
    assert want in msg and "runs/a/latest.pt" in msg and "\n" not in msg, msg
