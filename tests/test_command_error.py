"""experiments/command_error.py: open-loop chunk comparison against the recorded expert."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from forcediff.data.synthetic import make_synthetic_buffer

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("command_error", ROOT / "experiments" / "command_error.py")
command_error = importlib.util.module_from_spec(spec)
spec.loader.exec_module(command_error)


class ReplayingPolicy:
    """Returns the recorded expert chunk that follows each observation (found by its pose), plus
    a fixed position offset: the measured error must be exactly that offset."""

    n_obs_steps, n_action_steps = 2, 8

    def __init__(self, episode, offset):
        self.ep, self.offset = episode, np.asarray(offset, dtype=np.float32)

    def predict_action(self, obs, generator=None):
        out = []
        for pose in obs["tcp_pose"][:, -1].numpy():
            t = int(np.argmin(np.abs(self.ep["tcp_pose"] - pose).sum(-1)))
            chunk = self.ep["action"][t:t + 8].copy()
            chunk[:, :3] += self.offset
            out.append(chunk)
        return torch.from_numpy(np.stack(out))


def test_errors_are_the_policys_offset_and_contact_splits_by_measured_force(tmp_path):
    buf = make_synthetic_buffer(tmp_path / "b.zarr", 1, 40, seed=2)
    ep = buf.get_episode(0)
    m = command_error.measure(ReplayingPolicy(ep, [0.003, -0.004, 0.0]), buf, [0], every=8, contact_n=5.0)
    assert len(m["pos_err"]) == 5 * 8                     # t = 0, 8, ..., 32: five full chunks
    np.testing.assert_allclose(m["pos_err"], np.tile([0.003, -0.004, 0.0], (40, 1)), atol=1e-6)
    s = command_error.summarise(m)
    assert s["all"]["pos_err_mm_median"] == pytest.approx(5.0, abs=1e-3)   # |(3, -4, 0)| mm
    assert s["all"]["grip_disagree_pct"] == 0.0 and s["all"]["yaw_err_deg_median"] == pytest.approx(0.0)
    f = np.linalg.norm(ep["wrench"][[0, 8, 16, 24, 32], :3], axis=-1)
    assert m["contact"].reshape(5, 8)[:, 0].tolist() == (f > 5.0).tolist()
    assert "| all |" in command_error.format_table(s)
    # a constant offset leaves the path's smoothness alone: the step sizes after the first are
    # the expert's own (the first includes the offset from the current TCP)
    steps = m["step_policy"].reshape(5, 8)[:, 1:]
    np.testing.assert_allclose(steps, m["step_expert"].reshape(5, 8)[:, 1:], atol=1e-6)
    chunks = ep["action"][:40, :3].reshape(5, 8, 3)
    np.testing.assert_allclose(m["step_expert"].reshape(5, 8)[:, 1:],
                               np.linalg.norm(np.diff(chunks, axis=1), axis=-1), atol=1e-6)
