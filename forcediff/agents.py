"""Agents that are not scripted experts: the trained policy behind the rollout loop's
:class:`~forcediff.rollout.Agent` interface."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from forcediff.schema import OBS_KEYS


class PolicyAgent:
    """Runs a :class:`~forcediff.model.policy.DiffusionPolicy` in the rollout loop.

    :meth:`act` (one episode) and :meth:`act_batch` (several episodes in lockstep, see
    :func:`forcediff.rollout.run_lockstep`) stack the observation histories into one batch, run
    ``predict_action`` once and return one (n_action_steps, 8) float32 chunk per episode. Every
    episode (slot) has its own noise generator seeded ``seed + scene seed``, so its sampling
    noise is the same whatever batch it runs in; :meth:`act` is slot 0.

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
        self._generators: dict[int, Any] = {}

    def reset(self, seed: int | None) -> None:
        self.reset_slot(0, seed)

    def reset_slot(self, slot: int, seed: int | None) -> None:
        """New episode in ``slot``: its noise generator restarts at ``seed + scene seed``."""
        import torch

        gen = torch.Generator(device=self.device)
        gen.manual_seed(self.base_seed + int(seed or 0))
        self._generators[int(slot)] = gen

    def act(self, obs_history: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        return self.act_batch([0], [obs_history], [info])[0]

    def act_batch(self, slots: Sequence[int], histories: Sequence[Mapping[str, np.ndarray]],
                  infos: Sequence[Mapping[str, Any]]) -> list[np.ndarray]:
        """One chunk per slot from one batched ``predict_action`` (B = len(slots))."""
        import torch

        if len(histories) != len(slots):
            raise ValueError(f"{len(histories)} observation histories for {len(slots)} slots")
        for slot in slots:
            if slot not in self._generators:
                self.reset_slot(slot, None)
        batch = {k: torch.from_numpy(np.stack([np.asarray(h[k]) for h in histories])).to(self.device)
                 for k in OBS_KEYS if k in histories[0]}
        with torch.inference_mode():
            actions = self.policy.predict_action(batch, generator=[self._generators[s] for s in slots])
        out = actions.float().cpu().numpy().astype(np.float32)
        return [out[i] for i in range(len(slots))]

