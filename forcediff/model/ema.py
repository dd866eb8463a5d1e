"""Exponential moving average of a model's weights (Diffusion Policy's EMAModel schedule).

decay(step) = clamp(1 − (1 + s / inv_gamma) ** −power, min_value, max_value) with
s = step − update_after_step − 1, and 0 while s ≤ 0; defaults power 0.75, max 0.9999, so the
average warms up quickly and settles at a 10,000-step horizon. The averaged copy is what
evaluation and deployment run.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm


class EMAModel:
    """Keeps ``averaged_model``, an EMA copy of ``model``.

    Trainable parameters are averaged; frozen parameters, BatchNorm parameters and all buffers
    (BatchNorm statistics, the normaliser) are copied from the live model at each step.

    Args:
        model: the model being trained (its architecture is deep-copied once).
        power, max_value, min_value, inv_gamma, update_after_step: the decay schedule above.
    """

    def __init__(self, model: nn.Module, power: float = 0.75, max_value: float = 0.9999,
                 min_value: float = 0.0, inv_gamma: float = 1.0, update_after_step: int = 0):
        if not 0.0 <= min_value <= max_value <= 1.0:
            raise ValueError(f"EMA needs 0 <= min_value <= max_value <= 1, got {min_value}, {max_value}")
        self.averaged_model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_value, self.min_value = float(power), float(max_value), float(min_value)
        self.inv_gamma, self.update_after_step = float(inv_gamma), int(update_after_step)
        self.optimization_step = 0
        self.decay = 0.0

    def get_decay(self, optimization_step: int) -> float:
        """The decay used at ``optimization_step`` (0-based count of previous updates)."""
        s = max(0, optimization_step - self.update_after_step - 1)
        if s <= 0:
            return 0.0
        value = 1.0 - (1.0 + s / self.inv_gamma) ** -self.power
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """Fold the current weights of ``model`` into the average."""
        self.decay = self.get_decay(self.optimization_step)
        avg, live, copy_dst, copy_src = [], [], [], []
        for mod, ema_mod in zip(model.modules(), self.averaged_model.modules()):
            bn = isinstance(mod, _BatchNorm)
            for p, e in zip(mod.parameters(recurse=False), ema_mod.parameters(recurse=False)):
                if bn or not p.requires_grad:
                    copy_dst.append(e)
                    copy_src.append(p.detach())
                else:
                    avg.append(e)
                    live.append(p.detach().to(e.dtype))
            for b, e in zip(mod.buffers(recurse=False), ema_mod.buffers(recurse=False)):
                copy_dst.append(e)
                copy_src.append(b)
        if avg:
            torch._foreach_lerp_(avg, live, 1.0 - self.decay)
        for e, s in zip(copy_dst, copy_src):
            e.copy_(s)
        self.optimization_step += 1

    def state_dict(self) -> dict:
        """Schedule state (plain values; the weights are ``averaged_model.state_dict()``)."""
        return {"optimization_step": self.optimization_step, "decay": self.decay, "power": self.power,
                "max_value": self.max_value, "min_value": self.min_value, "inv_gamma": self.inv_gamma,
                "update_after_step": self.update_after_step}

    def load_state_dict(self, state: dict) -> None:
        self.optimization_step = int(state["optimization_step"])
        self.decay = float(state.get("decay", 0.0))
        for k in ("power", "max_value", "min_value", "inv_gamma"):
            if k in state:
                setattr(self, k, float(state[k]))
        if "update_after_step" in state:
            self.update_after_step = int(state["update_after_step"])
