"""Modality influence on a constructed policy whose dependence on each input is known."""

import numpy as np
import pytest
import torch

from forcediff.analysis.influence import (
    action_change,
    influence_markdown,
    modality_influence,
    observation_windows,
)
from forcediff.schema import OBS_FIELDS

GAIN = 0.01      # m of commanded position per N of wrench force
NOISE = 0.001    # m, sampling noise of the fake "diffusion" policy


class WrenchPolicy(torch.nn.Module):
    """Action position = GAIN x the latest wrench force (+ sampling noise); ignores the rest.
    With the wrench masked (``modalities['wrench'] = False``) it sees zeros, as the real one."""

    def __init__(self, wrench=True):
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.modalities = {"wrench": wrench, "tactile": False}

    def predict_action(self, obs, generator=None):
        w = obs["wrench"][:, -1, :3].double()
        if not self.modalities["wrench"]:
            w = torch.zeros_like(w)
        B = w.shape[0]
        noise = torch.randn(B, 8, 3, generator=generator, dtype=torch.float64)
        a = torch.zeros(B, 8, 8, dtype=torch.float64)
        a[..., 0:3] = GAIN * w[:, None, :] + NOISE * noise
        a[..., 6] = 1.0
        a[..., 7] = (obs["pressure"][:, -1, 0] < -6.9).double()[:, None]
        return a


def _episodes(n_eps=3, T=12, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_eps):
        ep = {}
        for k, f in OBS_FIELDS.items():
            if f.dtype == np.uint8:
                ep[k] = rng.integers(0, 256, (T, *f.shape), dtype=np.uint8)
            else:
                ep[k] = rng.normal(0, 5, (T, *f.shape)).astype(np.float32)
        eps.append(ep)
    return eps


def test_windows_are_consecutive_real_observations():
    eps = _episodes()
    obs = observation_windows(eps, n=20, seed=1)
    assert obs["camera"].shape == (20, 2, 128, 128, 3) and obs["camera"].dtype == np.uint8
    assert obs["tactile"].shape == (20, 2, 2, 49, 3)
    all_w = np.concatenate([e["wrench"] for e in eps])
    for w in obs["wrench"]:
        i = int(np.flatnonzero((all_w == w[0]).all(1))[0])
        np.testing.assert_array_equal(all_w[i + 1], w[1])


def test_influence_finds_the_used_input_and_exact_zero_for_ignored_or_masked():
    obs = observation_windows(_episodes(), n=24, seed=2)
    rep = modality_influence(WrenchPolicy(), obs, name="wrench")
    # ignored inputs: the same sampling noise gives identical actions
    for k in ("camera", "tactile", "tcp_pose"):
        for m in ("mean", "shuffle"):
            assert rep.effects[k][m]["pos_mm"] == 0.0
    # mean replacement: exact expected change GAIN * |w_b - mean w| in mm
    w = obs["wrench"][:, -1, :3].astype(np.float64)
    mean_w = obs["wrench"].astype(np.float64).mean(axis=(0, 1))[:3]
    expected = 1000 * GAIN * np.linalg.norm(w - mean_w, axis=1).mean()
    assert rep.effects["wrench"]["mean"]["pos_mm"] == pytest.approx(expected, rel=1e-5)
    assert rep.effects["wrench"]["shuffle"]["ratio"] > 10     # far above the sampling-noise floor
    assert 0.5 < rep.noise["pos_mm"] < 5                        # ~ sqrt(2)·1 mm·E|N3| ≈ 2.3 mm
    assert rep.effects["pressure"]["shuffle"]["grip"] > 0 and rep.effects["pressure"]["mean"]["pos_mm"] == 0

    masked = modality_influence(WrenchPolicy(wrench=False), obs, name="baseline")
    assert masked.masked == ["wrench", "tactile"]
    assert masked.effects["wrench"]["mean"]["pos_mm"] == 0.0
    assert masked.effects["wrench"]["shuffle"]["grip"] == 0.0
    md = influence_markdown({"wrench": rep, "baseline": masked})
    assert "| baseline |" in md and "(masked)" in md


def test_action_change_units():
    a = np.zeros((1, 8, 8))
    a[..., 6] = 1.0
    b = a.copy()
    b[..., 0] = 0.002                                   # 2 mm
    b[..., 5], b[..., 6] = np.sin(np.pi / 12), np.cos(np.pi / 12)   # 30 degrees of yaw
    b[..., 7] = 1.0
    c = action_change(a, b)
    assert c["pos_mm"] == pytest.approx(2.0) and c["yaw_deg"] == pytest.approx(30.0) and c["grip"] == 1.0
    with pytest.raises(ValueError):
        action_change(a, b[:, :4])


def test_mean_replacement_keeps_dtypes_and_unit_quaternions():
    from forcediff.analysis.influence import _replace

    obs = observation_windows(_episodes(), n=10, seed=3)
    rng = np.random.default_rng(0)
    m = _replace(obs, "tcp_pose", "mean", rng)
    np.testing.assert_allclose(np.linalg.norm(m["tcp_pose"][..., 3:7], axis=-1), 1.0, rtol=1e-6)
    c = _replace(obs, "camera", "mean", rng)["camera"]
    assert c.dtype == np.uint8 and np.all(c == c[0, 0])
    s = _replace(obs, "wrench", "shuffle", rng)["wrench"]
    assert not any(np.array_equal(s[i], obs["wrench"][i]) for i in range(10))   # no sample keeps its own
