"""Agents that are not scripted experts: the trained policy behind the rollout loop's
:class:`~forcediff.rollout.Agent` interface."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from forcediff.schema import OBS_KEYS


class PolicyAgent:
    """Runs a :class:`~forcediff.model.policy.DiffusionPolicy` in the rollout loop.

    Each call to :meth:`act` stacks the observation history into a batch of one, runs
    ``predict_action`` and returns its (n_action_steps, 8) chunk as float32 numpy.

    Args:
        policy: a DiffusionPolicy (eval mode is set here).
        device: torch device for inference.
        seed: base seed of the sampling noise; episode ``s`` uses ``seed + s`` so that a
            rollout is deterministic given the scene seed.
        env: ignored (agents are built uniformly as ``factory(env=env)``).
    """

    def __init__(self, policy, device: str = "cpu", seed: int = 0, env=None):
        import torch

        self.policy = policy.eval().to(device)
        self.device = torch.device(device)
        self.base_seed = int(seed)
        self.n_obs_steps = int(getattr(policy, "n_obs_steps", 2))
        mods = getattr(policy, "modalities", {})
        self.name = "diffusion_policy"
        self.version = "wrench={},tactile={}".format(mods.get("wrench"), mods.get("tactile"))
        self._generator = None

    def reset(self, seed: int | None) -> None:
        import torch

        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(self.base_seed + int(seed or 0))

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        import torch

        if self._generator is None:
            self.reset(None)
        batch = {k: torch.from_numpy(np.ascontiguousarray(obs_history[k]))[None].to(self.device)
                 for k in OBS_KEYS if k in obs_history}
        with torch.inference_mode():
            actions = self.policy.predict_action(batch, generator=self._generator)
        return actions[0].float().cpu().numpy().astype(np.float32)


def load_policy_agent(checkpoint: str, device: str = "cpu", seed: int = 0, env=None) -> PolicyAgent:
    """Build a :class:`PolicyAgent` from a checkpoint path (EMA weights, stored masks)."""
    from forcediff import load_policy

    return PolicyAgent(load_policy(checkpoint, device=device), device=device, seed=seed)
