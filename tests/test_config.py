"""Training configs: every ablation composes with the right masks, a missing ablation stops at
once naming the four choices, typos and impossible values fail at start-up naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from forcediff.modalities import ABLATIONS, ablation_name
from forcediff.workspace.config import ConfigError, validate_config

CONF = Path(__file__).resolve().parents[1] / "conf"


def _compose(overrides: list[str], return_hydra_config: bool = False):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=overrides, return_hydra_config=return_hydra_config)


def test_the_four_ablations_are_the_papers_masks():
    assert ABLATIONS == {
        "baseline": {"wrench": False, "tactile": False},
        "wrench": {"wrench": True, "tactile": False},
        "tactile": {"wrench": False, "tactile": True},
        "wrench_tactile": {"wrench": True, "tactile": True},
    }


@pytest.mark.parametrize("name", list(ABLATIONS))
@pytest.mark.parametrize("scale", ["paper", "smoke", "test", "desk"])
def test_every_ablation_composes_and_sets_its_masks(name, scale):
    cfg = _compose([f"+ablation={name}", f"scale={scale}"])
    c = validate_config(cfg)
    want = ABLATIONS[name]
    assert {"wrench": c.modalities.wrench, "tactile": c.modalities.tactile} == want
    # the policy's masks read the same top-level values (config mirrors the constructor)
    assert OmegaConf.to_container(cfg.policy.modalities, resolve=True) == want
    assert ablation_name(OmegaConf.to_container(cfg.modalities)) == name
    assert c.scale_name == scale
    assert cfg.policy._target_.startswith("forcediff.")


def test_ablation_group_is_the_one_table():
    """``+ablation=NAME`` comes from forcediff.modalities.ABLATIONS (no second copy in conf/)
    and sets nothing but the top-level ``modalities``."""
    assert not (CONF / "ablation").exists()
    base = OmegaConf.to_container(_compose([]), resolve=False)
    for name, mask in ABLATIONS.items():
        cfg = OmegaConf.to_container(_compose([f"+ablation={name}"]), resolve=False)
        assert cfg["modalities"] == mask
        assert {k: v for k, v in cfg.items() if k != "modalities"} == \
            {k: v for k, v in base.items() if k != "modalities"}


def test_missing_ablation_stops_naming_the_four_choices():
    cfg = _compose([])
    assert {"modalities.wrench", "modalities.tactile"} <= OmegaConf.missing_keys(cfg)
    with pytest.raises(SystemExit) as e:
        validate_config(cfg)
    msg = str(e.value)
    for name in ABLATIONS:
        assert name in msg
    assert "+ablation=" in msg


def test_optimiser_schedule_and_ema_are_diffusion_policy_defaults():
    c = validate_config(_compose(["+ablation=wrench_tactile"]))
    t = c.training
    assert (t.lr, list(t.betas), t.weight_decay) == (1e-4, [0.95, 0.999], 1e-6)
    assert (t.lr_scheduler, t.lr_warmup_steps) == ("cosine", 500)
    assert (t.ema.enabled, t.ema.power, t.ema.max_value) == (True, 0.75, 0.9999)
    assert t.device == "auto" and t.bf16 is False
    # paper scale: 100 demos, 200 epochs, batch 64, paper-size UNet
    assert (c.task.n_demos, t.num_epochs, c.data.batch_size) == (100, 200, 64)
    assert c.policy.down_dims == [512, 1024, 2048]
    assert c.logging.mode == "disabled"
    assert c.task.source == "sim" and c.task.name == "sim_cabinet"


def test_hydra_settings_keep_the_working_directory():
    cfg = _compose(["+ablation=baseline"], return_hydra_config=True)
    assert cfg.hydra.job.chdir is False
    assert "baseline" in str(cfg.hydra.runtime.choices.ablation)


def test_real_task_composes():
    c = validate_config(_compose(["+ablation=tactile", "task=real_cabinet"]))
    assert c.task.source == "real" and c.task.env is None


def test_mistyped_key_fails_naming_it():
    with pytest.raises(Exception, match="lrr"):
        _compose(["+ablation=baseline", "training.lrr=1"])


def test_wrong_type_fails_naming_the_key():
    with pytest.raises(Exception, match="lr"):
        _compose(["+ablation=baseline", "training.lr=fast"])


@pytest.mark.parametrize("override,key", [
    ("data.val_fraction=1.5", "data.val_fraction"),
    ("training.lr=-1", "training.lr"),
    ("training.num_epochs=0", "training.num_epochs"),
    ("training.device=tpu", "training.device"),
    ("logging.mode=loud", "logging.mode"),
    ("task.source=moon", "task.source"),
    ("training.betas=[0.9]", "training.betas"),
])
def test_impossible_values_fail_naming_the_key(override, key):
    cfg = _compose(["+ablation=baseline", override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate_config(cfg)


def test_targets_outside_forcediff_are_refused():
    cfg = _compose(["+ablation=baseline", "policy._target_=os.system"])
    with pytest.raises(ConfigError, match=r"policy\._target_"):
        validate_config(cfg)
    cfg = _compose(["+ablation=baseline", "+policy.encoder={_target_: builtins.eval}"])
    with pytest.raises(ConfigError, match=r"policy\.encoder\._target_"):
        validate_config(cfg)
