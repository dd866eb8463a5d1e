"""experiments/operator_study.py: the warning / reaction count, the study's env specs (arm,
desk perturbation) and the learnability commands the ablation study accepts."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


study = _load("operator_study")


def test_warnings_and_reactions_count_onsets_and_motion_within_0_8_s():
    from forcediff.safety import F_NET, F_PEAK

    n = 40
    f_net, f_peak = np.zeros(n), np.zeros(n)
    pos = np.zeros((n, 3))
    f_net[5:8] = 0.85 * F_NET            # onset at 5: the TCP moves 1 cm at step 9 -> reacted
    pos[9:, 0] = -0.01
    f_peak[20] = 0.9 * F_PEAK            # onset at 20: it stays put -> not reacted
    f_net[30] = 0.79 * F_NET             # below 80 %: no warning
    assert study.warnings_and_reactions(f_net, f_peak, pos) == (2, 1)


def test_env_spec_arms_and_the_desk_perturbation():
    from omegaconf import OmegaConf

    desk = study.env_spec("desk")
    assert desk["physics"] == {"kp_lin": 1000.0, "damping_lin": 87.0} and desk["n_obstacles"] == [16, 20]
    paper = study.env_spec("paper", arm="paper", perturb="desk")
    assert paper["_target_"].endswith("PerturbedExecution")
    assert paper["env"]["physics"] == {} and paper["env"]["n_obstacles"] == [25, 28]
    want = OmegaConf.to_container(OmegaConf.load(ROOT / "conf/scale/desk.yaml").task.collect_perturbation)
    assert {k: paper[k] for k in want} == want and (want["p_chunk"], want["p_overshoot"]) == (0.0, 0.5)
    offsets = study.env_spec("desk", perturb="offsets")
    assert offsets["p_chunk"] == 0.4 and offsets["sigma"] == want["sigma"] == 0.008
    with pytest.raises(ValueError, match="choose one of"):
        study.env_spec("desk", perturb="sideways")


def test_the_operator_at_the_desk_arm_is_the_desk_scale_s():
    from omegaconf import OmegaConf

    desk = OmegaConf.to_container(OmegaConf.load(ROOT / "conf/scale/desk.yaml").task.agent)
    spec = study.agent_spec("operator", "desk")
    assert spec == {**study.AGENTS["operator"], **desk} and spec["push_lead_m"] == 0.02
    assert study.agent_spec("operator", "paper") == study.AGENTS["operator"]
    assert "push_lead_m" not in study.AGENTS["operator"]
    assert study.agent_spec("oracle", "desk") == study.AGENTS["oracle"]


def test_learnability_commands_are_the_ablation_study_s():
    from forcediff.study.config import ABLATION_CONFIG, compose_study, split_arguments

    cmds = study.learnability_commands({"operator": Path("a.zarr"), "oracle": Path("b.zarr")}, 2)
    assert set(cmds) == {"operator", "oracle"}
    assert cmds["oracle"][1].endswith("experiments/ablation_study.py")
    mine, train_o, eval_o = split_arguments(cmds["oracle"][2:], "ablation_study.py")
    cfg = compose_study(ABLATION_CONFIG, mine)
    assert cfg.dataset == "b.zarr" and cfg.scale == "desk"
    assert (cfg.first_scene, cfg.n_scenes, cfg.curve, cfg.expert) == (40, 10, False, False)
    assert Path(cfg.out) == study.LEARN_OUT / "oracle"
    assert "train:wrench_tactile" in cfg.only and not train_o and not eval_o


@pytest.mark.parametrize("spec, out", [("0-3", [0, 1, 2, 3]), ("0,5,7-8", [0, 5, 7, 8])])
def test_scene_list(spec, out):
    assert study.scene_list(spec) == out


def test_encoder_comparison_commands_compose_and_fill_the_same_budget():
    from conftest import compose_train_config

    from forcediff.study.config import ABLATION_CONFIG, compose_study, split_arguments

    comparison = _load("encoder_comparison")
    bench = {"end_to_end_step_s": 2.0, "frozen_step_s": 0.5}
    steps = {}
    for name in ("scratch", "finetune", "frozen"):
        cmd = comparison.variant_command(name, bench, 1600.0, Path("a.zarr"), 2)
        mine, train_o, eval_o = split_arguments(cmd[2:], "ablation_study.py")
        cfg = compose_study(ABLATION_CONFIG, mine)
        assert (cfg.dataset, cfg.first_scene, cfg.n_scenes, cfg.ship) == ("a.zarr", 40, 10, False)
        assert Path(cfg.out) == comparison.OUT / name and not eval_o
        given = dict(o.split("=", 1) for o in train_o)
        steps[name] = int(given["training.num_epochs"]) * int(given["training.max_steps_per_epoch"])
        assert given["policy.freeze_camera"] == given["policy.freeze_tactile"]
        assert (given["policy.freeze_camera"] == "true") == (name == "frozen")
        assert given["policy.camera_pretrained"] == given["policy.tactile_pretrained"]
        assert (given["policy.camera_pretrained"] == "sim") == (name != "scratch")
    # 1600 s at 2.0 s a step is 800 steps; at 0.5 s, 3200
    assert steps == {"scratch": 800, "finetune": 800, "frozen": 3200}
    train = compose_train_config(["+ablation=wrench_tactile", "scale=desk", *train_o])  # frozen's
    assert train.policy.freeze_camera and train.policy.tactile_pretrained == "sim"
    assert train.training.num_epochs * train.training.max_steps_per_epoch == 3200
    with pytest.raises(SystemExit, match="frozen_step_s"):
        comparison.variant_command("frozen", {"end_to_end_step_s": 2.0}, 1600.0, Path("a.zarr"), 2)
