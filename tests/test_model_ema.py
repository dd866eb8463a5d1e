"""EMA of the weights: Diffusion Policy's decay schedule and exact averaging."""

import pytest
import torch
from torch import nn

from forcediff.model.ema import EMAModel


def test_decay_schedule_power_075_capped_at_09999():
    ema = EMAModel(nn.Linear(2, 2))
    assert ema.get_decay(0) == 0.0 and ema.get_decay(1) == 0.0
    assert ema.get_decay(2) == pytest.approx(1 - 2 ** -0.75)
    assert ema.get_decay(11) == pytest.approx(1 - 11 ** -0.75)
    assert ema.get_decay(10 ** 9) == 0.9999


def test_average_is_exact_and_buffers_are_copied():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    ema = EMAModel(model)
    expected = [p.detach().clone() for p in model[0].parameters()]
    for step in range(5):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
            model[1].running_mean.add_(1.0)
        d = ema.get_decay(step)
        expected = [d * e + (1 - d) * p.detach() for e, p in zip(expected, model[0].parameters())]
        ema.step(model)
    for e, p in zip(expected, ema.averaged_model[0].parameters()):
        torch.testing.assert_close(p, e, rtol=1e-6, atol=1e-6)
    assert torch.equal(ema.averaged_model[1].running_mean, model[1].running_mean)
    assert torch.equal(ema.averaged_model[1].weight, model[1].weight)      # BatchNorm copied
    state = ema.state_dict()
    other = EMAModel(model)
    other.load_state_dict(state)
    assert other.optimization_step == 5 and other.decay == ema.decay
