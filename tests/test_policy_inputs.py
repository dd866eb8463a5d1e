"""Inputs the policy refuses instead of repairing: float images outside [0, 1] or with NaN/inf
(LeRobot's select_action, Diffusion Policy's adapter), tcp_pose quaternions that are not unit,
an empty batch, and impossible sampling settings; the explicit conversion a user with another
convention makes gives the native actions."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_POLICY, tiny_policy

from forcediff.adapters import FLOAT_IMAGE_TOLERANCE, DiffusionPolicyAdapter, image_from_float
from forcediff.data.synthetic import synthetic_episode
from forcediff.model.policy import DiffusionPolicy
from forcediff.schema import OBS_KEYS, POSE_QUAT, QUAT_NORM_TOLERANCE, SchemaError

TINY = dict(TINY_POLICY, num_inference_steps=2)


@pytest.fixture(scope="module")
def episode():
    return {k: torch.from_numpy(v) for k, v in synthetic_episode(8, seed=7).items()}


@pytest.fixture(scope="module")
def policy(episode):
    return tiny_policy(episode, **TINY)


def history(ep, b: int = 1) -> dict[str, torch.Tensor]:
    return {k: torch.stack([ep[k][i:i + 2] for i in range(b)]) for k in OBS_KEYS}


def lerobot_batch(ep, image: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    cam = ep["camera"][:1].permute(0, 3, 1, 2).float() / 255.0 if image is None else image
    return {"observation.images.camera": cam, "observation.state": ep["tcp_pose"][:1],
            "observation.wrench": ep["wrench"][:1], "observation.tactile": ep["tactile"][:1],
            "observation.pressure": ep["pressure"][:1, 0]}


def _gen():
    return torch.Generator().manual_seed(0)


# ----------------------------------------------------------------------------- float images
def test_select_action_refuses_a_float_image_in_0_255_and_says_to_divide(policy, episode):
    """The reproduction: bytes passed as float used to be clamped to 99.6 % white."""
    raw = episode["camera"][:1].permute(0, 3, 1, 2).float()          # [0, 255], not [0, 1]
    assert float(raw.max()) > 1
    policy.reset()
    with pytest.raises(SchemaError, match=r"observation.images.camera.*expected \[0, 1\].*image / 255"):
        policy.select_action(lerobot_batch(episode, raw))
    policy.reset()   # the explicit conversion works and is what the native path sees
    got = policy.select_action(lerobot_batch(episode, raw / 255.0), generator=_gen())
    native = policy.predict_action(history({k: v[[0, 0]] for k, v in episode.items()}), generator=_gen())
    torch.testing.assert_close(got, native[:, 0], rtol=0, atol=0)


@pytest.mark.parametrize("value, what", [(float("nan"), "non-finite"), (float("inf"), "non-finite"),
                                         (-float("inf"), "non-finite"), (-0.2, "expected"),
                                         (1.5, "expected"), (300.0, "expected")])
def test_float_image_with_an_impossible_pixel_is_refused_naming_it(policy, episode, value, what):
    img = episode["camera"][:1].permute(0, 3, 1, 2).float() / 255.0
    img[0, 1, 5, 7] = value
    with pytest.raises(SchemaError, match=what):
        image_from_float(img, "observation.images.camera")
    if not math.isfinite(value):   # the index of the first bad pixel is named
        with pytest.raises(SchemaError, match=r"\[0, 1, 5, 7\]"):
            image_from_float(img, "camera")
    adapter = DiffusionPolicyAdapter(policy)
    obs = {k: v.clone() for k, v in history(episode).items()}
    obs["camera"] = obs["camera"].permute(0, 1, 4, 2, 3).float() / 255.0
    obs["camera"][0, 0, 0, 3, 3] = value
    with pytest.raises(SchemaError, match="'camera'"):
        adapter.predict_action(obs)


def test_float_image_within_half_a_grey_level_of_the_range_is_the_same_bytes():
    tol = 0.99 * FLOAT_IMAGE_TOLERANCE                 # float32 rounding of the bound itself aside
    x = torch.tensor([[[[-tol, 0.5, 1.0 + tol]]] * 3]).reshape(1, 3, 1, 3)
    got = image_from_float(x, "camera")
    assert got.dtype == torch.uint8 and got[0, 0].tolist() == [[0, 0, 0], [128, 128, 128], [255, 255, 255]]
    with pytest.raises(SchemaError, match="expected"):
        image_from_float(x * 1.003, "camera")
    with pytest.raises(SchemaError, match="got torch.uint8"):
        image_from_float((x.clamp(0, 1) * 255).to(torch.uint8), "camera")


# ----------------------------------------------------------------------------- quaternions
@pytest.mark.parametrize("scale", [0.0, 2.0, 1.0 + 3 * QUAT_NORM_TOLERANCE, 1.0 - 3 * QUAT_NORM_TOLERANCE])
def test_non_unit_quaternion_is_refused_with_its_norm(policy, episode, scale):
    obs = history(episode, b=2)
    obs["tcp_pose"] = obs["tcp_pose"].clone()
    obs["tcp_pose"][1, 1, POSE_QUAT] *= scale
    with pytest.raises(SchemaError, match=rf"'tcp_pose'\[1, 1\] has a quaternion of norm {scale:.6g}"):
        policy.predict_action(obs)
    adapter = DiffusionPolicyAdapter(policy)
    dp = {**obs, "camera": obs["camera"].permute(0, 1, 4, 2, 3).float() / 255.0}
    with pytest.raises(SchemaError, match="quaternion"):
        adapter.predict_action(dp)


def test_quaternion_within_the_tolerance_is_accepted_and_renormalising_is_explicit(policy, episode):
    obs = history(episode)
    q = obs["tcp_pose"][..., POSE_QUAT]
    assert torch.allclose(q.norm(dim=-1), torch.ones(1, 2), atol=1e-6)
    near = {**obs, "tcp_pose": obs["tcp_pose"].clone()}
    near["tcp_pose"][..., POSE_QUAT] *= 1.0 + 0.5 * QUAT_NORM_TOLERANCE
    assert torch.isfinite(policy.predict_action(near, generator=_gen())).all()
    doubled = {**obs, "tcp_pose": obs["tcp_pose"].clone()}
    doubled["tcp_pose"][..., POSE_QUAT] *= 2
    fixed = doubled["tcp_pose"].clone()
    fixed[..., POSE_QUAT] = fixed[..., POSE_QUAT] / fixed[..., POSE_QUAT].norm(dim=-1, keepdim=True)
    torch.testing.assert_close(policy.predict_action({**doubled, "tcp_pose": fixed}, generator=_gen()),
                               policy.predict_action(obs, generator=_gen()), rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------- batch size
def test_empty_batch_is_one_clear_error_everywhere(policy, episode):
    empty = {k: v[:0] for k, v in history(episode).items()}
    with pytest.raises(SchemaError, match=r"predict_action: batch size 0.*B >= 1"):
        policy.predict_action(empty)
    with pytest.raises(SchemaError, match="batch size 0"):
        policy.predict_action_sequence(empty)
    policy.reset()
    with pytest.raises(SchemaError, match="batch size 0"):
        policy.select_action({k: v[:0] for k, v in lerobot_batch(episode).items()})
    dp = {**empty, "camera": empty["camera"].permute(0, 1, 4, 2, 3).float()}
    with pytest.raises(SchemaError, match="batch size 0"):
        DiffusionPolicyAdapter(policy).predict_action(dp)


# ----------------------------------------------------------------------------- sampling settings
@pytest.mark.parametrize("kwargs, key", [
    ({"ddim_eta": float("nan")}, "ddim_eta"), ({"ddim_eta": float("inf")}, "ddim_eta"),
    ({"ddim_eta": -0.1}, "ddim_eta"), ({"ddim_eta": 1.5}, "ddim_eta"), ({"ddim_eta": "0"}, "ddim_eta"),
    ({"ddim_eta": True}, "ddim_eta"), ({"num_train_timesteps": 0}, "num_train_timesteps"),
    ({"num_inference_steps": 0}, "num_inference_steps"), ({"num_inference_steps": 2.5},
                                                          "num_inference_steps"),
    ({"num_inference_steps": 101}, "num_inference_steps"),
])
def test_impossible_sampling_settings_are_refused_at_construction(kwargs, key):
    with pytest.raises(ValueError, match=key):
        DiffusionPolicy({"wrench": True, "tactile": True}, **{**TINY, **kwargs})


def test_possible_sampling_settings_build():
    for eta in (0, 0.0, 0.5, 1.0):
        assert DiffusionPolicy({"wrench": False, "tactile": False}, **{**TINY,
                                                                       "ddim_eta": eta}).ddim_eta == eta
