"""Normalizer: 'limits' to [-1, 1], range epsilon, canonical quaternions, fixed image maps,
state-dict round trip."""

import numpy as np
import pytest
import torch

from forcediff.data.normalizer import Normalizer
from forcediff.schema import binary_pressure, make_action
from forcediff.tactile import tactile_image


def _lowdim(n=200, seed=0):
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-0.6, 0.6, n)
    pos = rng.uniform([0.0, -0.2, 0.05], [0.5, 0.2, 0.3], (n, 3))
    action = np.stack([make_action(p, y, s) for p, y, s in zip(pos, yaw, rng.random(n) < 0.5)])
    pose = action[:, :7].copy()
    pose[::3, 3:7] *= -1.0  # the same orientations with the other quaternion sign
    wrench = rng.normal(0, 5, (n, 6)).astype(np.float32)
    return {"tcp_pose": pose, "wrench": wrench, "action": action}


def test_limits_map_data_range_to_minus_one_one():
    data = _lowdim()
    norm = Normalizer().fit(data)
    for key in ("wrench", "action"):
        y = norm.normalize(key, torch.as_tensor(data[key])).numpy()
        varying = np.ptp(data[key], axis=0) > 1e-3
        np.testing.assert_allclose(y.min(0)[varying], -1.0, atol=1e-5)
        np.testing.assert_allclose(y.max(0)[varying], 1.0, atol=1e-5)
    # hand check one component: wrench fx
    lo, hi = data["wrench"][:, 0].min(), data["wrench"][:, 0].max()
    x = torch.tensor([[lo, 0, 0, 0, 0, 0], [(lo + hi) / 2, 0, 0, 0, 0, 0]], dtype=torch.float32)
    np.testing.assert_allclose(norm.normalize("wrench", x)[:, 0].numpy(), [-1.0, 0.0], atol=1e-5)


def test_constant_components_do_not_divide_by_zero_and_map_to_zero():
    data = _lowdim()
    norm = Normalizer().fit(data)
    # qx, qy are exactly 0 under level orientation: range 0 -> scale 1, value maps to 0
    for key in ("tcp_pose", "action"):
        y = norm.normalize(key, torch.as_tensor(data[key]))
        assert torch.isfinite(y).all()
        np.testing.assert_array_equal(y[:, 3:5].numpy(), 0.0)
        np.testing.assert_array_equal(getattr(norm, f"{key}_scale")[3:5].numpy(), 1.0)
    # a gripper that never closes is constant too
    data["action"][:, 7] = 0.0
    norm = Normalizer().fit(data)
    y = norm.normalize("action", torch.as_tensor(data["action"]))
    np.testing.assert_array_equal(y[:, 7].numpy(), 0.0)


def test_quaternions_are_canonicalised_before_fit_and_on_use():
    data = _lowdim()
    norm = Normalizer().fit(data)
    # fitted qw minimum is positive: the flipped poses were canonicalised before fitting
    assert norm.tcp_pose_min[6] > 0.9
    pose = torch.as_tensor(data["tcp_pose"])
    flipped = pose.clone()
    flipped[:, 3:7] *= -1
    torch.testing.assert_close(norm.normalize("tcp_pose", pose), norm.normalize("tcp_pose", flipped))
    a = torch.as_tensor(data["action"])
    a_neg = a.clone()
    a_neg[:, 3:7] *= -1
    back = norm.unnormalize("action", norm.normalize("action", a_neg))
    torch.testing.assert_close(back, a, atol=1e-5, rtol=0)  # canonical sign comes back


def test_round_trip_on_batched_inputs():
    data = _lowdim()
    norm = Normalizer().fit(data)
    for key in ("tcp_pose", "wrench", "action"):
        x = torch.as_tensor(data[key][:32]).reshape(4, 8, -1)  # (B, T, D)
        want = x.clone()
        if key != "wrench":  # comes back in the canonical hemisphere (qw >= 0 here)
            want[..., 3:7] = torch.where(want[..., 6:7] < 0, -want[..., 3:7], want[..., 3:7])
        y = norm.normalize(key, x)
        assert y.shape == x.shape and y.dtype == torch.float32
        torch.testing.assert_close(norm.unnormalize(key, y), want, atol=1e-5, rtol=0)


def test_fixed_maps_camera_tactile_pressure():
    norm = Normalizer()
    cam = torch.tensor([0, 51, 255], dtype=torch.uint8)
    np.testing.assert_allclose(norm.normalize("camera", cam).numpy(), [0.0, 0.2, 1.0], atol=1e-7)
    img = torch.tensor([0, 127, 255], dtype=torch.uint8)
    np.testing.assert_allclose(norm.normalize("tactile", img).numpy(), [-1.0, 127 / 127.5 - 1, 1.0],
                               atol=1e-7)
    forces = np.random.default_rng(1).normal(0, 2, (3, 2, 49, 3)).astype(np.float32)
    want = tactile_image(forces).astype(np.float32) / 127.5 - 1.0
    img = torch.as_tensor(tactile_image(forces))
    np.testing.assert_array_equal(norm.normalize("tactile", img).numpy(), want)
    with pytest.raises(ValueError, match="raw taxel forces"):   # one owner of the image transform
        norm.normalize("tactile", torch.as_tensor(forces))
    kpa = torch.tensor([[0.0], [-6.0], [-7.0], [-30.0]])
    np.testing.assert_array_equal(norm.normalize("pressure", binary_pressure(kpa)).numpy().ravel(),
                                  [-1, -1, 1, 1])
    for key, x in (("camera", cam), ("tactile", img), ("pressure", binary_pressure(kpa))):
        torch.testing.assert_close(norm.unnormalize(key, norm.normalize(key, x)), x.float())


def test_state_dict_round_trip_into_a_fresh_normalizer():
    data = _lowdim()
    norm = Normalizer().fit(data)
    sd = norm.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    fresh = Normalizer()
    fresh.load_state_dict(sd)
    x = torch.as_tensor(data["action"])
    torch.testing.assert_close(fresh.normalize("action", x), norm.normalize("action", x))
    # and through torch.save/load(weights_only=True), nested like a policy checkpoint
    import io
    buf = io.BytesIO()
    torch.save({"normalizer": sd}, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)["normalizer"]
    again = Normalizer()
    again.load_state_dict(loaded)
    assert bool(again.fitted)
    torch.testing.assert_close(again.normalize("wrench", torch.as_tensor(data["wrench"])),
                               norm.normalize("wrench", torch.as_tensor(data["wrench"])))


def test_unfitted_use_and_unknown_key_raise():
    norm = Normalizer()
    with pytest.raises(RuntimeError, match="not fitted"):
        norm.normalize("action", torch.zeros(8))
    with pytest.raises(KeyError, match="bogus"):
        norm.normalize("bogus", torch.zeros(3))
    with pytest.raises(KeyError, match="wrench"):
        Normalizer().fit({"tcp_pose": np.zeros((3, 7)), "action": np.zeros((3, 8))})
    bad = _lowdim()
    bad["wrench"][0, 0] = np.nan
    with pytest.raises(ValueError, match="wrench"):
        Normalizer().fit(bad)


def test_constant_components_unnormalize_to_their_constant_whatever_the_network_gives():
    """z held at 6 cm by every demonstration: with scale 1 a sampler error of 0.3 would come back
    as 30 cm; the fitted constant comes back instead. Varying components are untouched."""
    data = _lowdim()
    data["action"][:, 2] = 0.06
    norm = Normalizer().fit(data)
    y = norm.normalize("action", torch.as_tensor(data["action"][:4]))
    y_off = y + 0.3   # a sampler that is off by 0.3 everywhere
    back = norm.unnormalize("action", y_off)
    np.testing.assert_allclose(back[:, 2].numpy(), 0.06, rtol=0, atol=1e-7)   # z pinned
    np.testing.assert_array_equal(back[:, 3:5].numpy(), 0.0)                  # qx, qy pinned
    lo, hi = data["action"][:, 0].min(), data["action"][:, 0].max()
    want_x = data["action"][:4, 0] + 0.3 * (hi - lo) / 2.0                    # x moves by 0.3 half-ranges
    np.testing.assert_allclose(back[:, 0].numpy(), want_x, rtol=0, atol=1e-5)
    mask, value = norm.constant_components("action")
    assert mask.tolist() == [False, False, True, True, True, False, False, False]
    assert value[2].item() == pytest.approx(0.06)
