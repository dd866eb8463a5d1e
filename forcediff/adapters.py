"""forcediff's policy in other projects' control loops.

LeRobot (``policy.reset()`` at an episode start, then ``policy.select_action(batch)`` once per
control step): :class:`LeRobotActionQueue`, a mixin of
:class:`~forcediff.model.policy.DiffusionPolicy`. Each call takes *one* observation per key,
in LeRobot's feature names and conventions (:data:`forcediff.data.lerobot.FEATURES`: images
(B, 3, H, W) float in [0, 1], ``observation.pressure`` (B,) or (B, 1)); the policy keeps its
own history of the last ``n_obs_steps`` observations (filled with copies of the first one
after a reset) and a queue of actions: when the queue is empty it samples a chunk of
``n_action_steps`` actions from the history and then returns them one per call, as LeRobot's
own Diffusion Policy does.

Diffusion Policy (``real-stanford/diffusion_policy``'s env runners call
``policy.predict_action(obs_dict)`` and read ``["action"]``): :class:`DiffusionPolicyAdapter`
wraps a policy and returns ``{"action": (B, n_action_steps, 8), "action_pred": (B, horizon, 8)}``;
its ``obs_dict`` has forcediff's keys with (B, n_obs_steps) leading axes and images in
Diffusion Policy's layout, (B, To, 3, H, W) float in [0, 1]. The native
``DiffusionPolicy.predict_action`` keeps its tensor return.

Both convert at the boundary only, then call the native sampler: with the same noise
(``generator``) they return the native actions exactly.

The Hugging Face Hub layout (``policy.save_pretrained(DIR)``, ``DiffusionPolicy.from_pretrained(DIR)``)
is the policy's own file format: :class:`forcediff.model.export.HubPretrained`.
"""

from __future__ import annotations

from collections import deque
from typing import Mapping

import numpy as np
import torch

from forcediff.schema import OBS_FIELDS, OBS_KEYS, SchemaError

IMAGE_KEYS: tuple[str, ...] = tuple(k for k, f in OBS_FIELDS.items() if f.dtype == np.uint8)
"""Schema keys holding uint8 images (H, W, 3), passed as float (3, H, W) in [0, 1] by LeRobot and
Diffusion Policy."""


FLOAT_IMAGE_TOLERANCE: float = 0.5 / 255.0
"""How far outside [0, 1] a float image value may lie: half a grey level, which
``round(x * 255)`` maps to 0 or 255 exactly as it would without the excess."""


def check_float_image(x: torch.Tensor, key: str) -> None:
    """Refuse a float image that is not in [0, 1] (:data:`FLOAT_IMAGE_TOLERANCE`) or holds NaN
    or inf, naming ``key``; one that looks like [0, 255] bytes says to divide by 255."""
    x = x.detach()
    if x.numel() == 0:
        return
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        idx = tuple(int(i) for i in torch.nonzero(~finite)[0])
        raise SchemaError(f"key '{key}'[{', '.join(map(str, idx))}] is {float(x[idx])} (non-finite); a float "
                          "image holds finite values in [0, 1]")
    lo, hi = float(x.min()), float(x.max())
    if lo >= -FLOAT_IMAGE_TOLERANCE and hi <= 1.0 + FLOAT_IMAGE_TOLERANCE:
        return
    hint = (" (it looks like bytes in [0, 255]: pass image / 255, or the uint8 image to the native "
            "predict_action)" if lo >= -FLOAT_IMAGE_TOLERANCE and hi <= 255.0 + 255 * FLOAT_IMAGE_TOLERANCE
            else "")
    raise SchemaError(f"key '{key}': float image values span [{lo:.6g}, {hi:.6g}], expected [0, 1]{hint}")


def image_from_float(x: torch.Tensor, key: str) -> torch.Tensor:
    """(..., 3, H, W) float in [0, 1] -> the schema's (..., H, W, 3) uint8 (round(x * 255)).

    Raises:
        SchemaError: ``x`` is not a float tensor, holds NaN/inf or values outside [0, 1]
            (:func:`check_float_image`: nothing is clamped into range).
    """
    if not x.is_floating_point():
        raise SchemaError(f"key '{key}': expected a float image in [0, 1] (..., 3, H, W), got {x.dtype}")
    check_float_image(x, key)
    return (x.float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).movedim(-3, -1)


def lerobot_observation(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One LeRobot observation batch (feature names, (B, ...)) -> schema observations (B, ...)."""
    from forcediff.data.lerobot import FEATURES

    out = {}
    for name, ft in FEATURES.items():
        if ft.key not in OBS_FIELDS:
            continue
        if name not in batch:
            raise SchemaError(f"select_action: batch has no {name!r} (forcediff's {ft.key!r}); "
                              f"expected {[n for n, f in FEATURES.items() if f.key in OBS_FIELDS]}")
        x = torch.as_tensor(batch[name])
        if ft.key in IMAGE_KEYS:
            x = image_from_float(x, name)
        elif x.ndim == 1 and OBS_FIELDS[ft.key].shape == (1,):
            x = x[:, None]                        # LeRobot gives shape-(1,) features as (B,)
        out[ft.key] = x
    return out


class LeRobotActionQueue:
    """``reset()`` / ``select_action(batch)`` with LeRobot's action-queue semantics, for a
    module with ``n_obs_steps``, ``n_action_steps`` and ``predict_action(obs, generator)``."""

    def reset(self) -> None:
        """Forget the observation history and the queued actions (call at an episode start)."""
        self._lerobot_obs: dict[str, deque] | None = None
        self._lerobot_actions: deque = deque()

    @torch.no_grad()
    def select_action(self, batch: Mapping[str, torch.Tensor],
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """The next action (B, 8) for one observation per key (LeRobot feature names).

        Args:
            batch: LeRobot observation features, each (B, ...) (see the module docstring).
            generator: noise of the chunk sampled on this call, if one is (same seed -> same chunk).
        """
        if not hasattr(self, "_lerobot_actions"):
            self.reset()
        obs = lerobot_observation(batch)
        if self._lerobot_obs is None:             # first call: the history is this observation
            self._lerobot_obs = {k: deque([v] * self.n_obs_steps, maxlen=self.n_obs_steps)
                                 for k, v in obs.items()}
        else:
            for k, v in obs.items():
                self._lerobot_obs[k].append(v)
        if not self._lerobot_actions:
            history = {k: torch.stack(list(q), dim=1) for k, q in self._lerobot_obs.items()}
            chunk = self.predict_action(history, generator=generator)       # (B, n_action_steps, 8)
            self._lerobot_actions.extend(chunk.unbind(dim=1))
        return self._lerobot_actions.popleft()


class DiffusionPolicyAdapter:
    """A forcediff policy behind Diffusion Policy's ``predict_action(obs_dict) -> dict``.

    Args:
        policy: a :class:`~forcediff.model.policy.DiffusionPolicy`.
    """

    def __init__(self, policy):
        self.policy = policy
        self.n_obs_steps = int(policy.n_obs_steps)
        self.n_action_steps = int(policy.n_action_steps)
        self.horizon = int(policy.horizon)

    @property
    def device(self) -> torch.device:
        return self.policy.device

    def reset(self) -> None:
        """Nothing to forget: Diffusion Policy's runners pass the whole history every call."""

    @torch.no_grad()
    def predict_action(self, obs_dict: Mapping[str, torch.Tensor],
                       generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``{"action": (B, n_action_steps, 8), "action_pred": (B, horizon, 8)}`` for observation
        histories (B, n_obs_steps, ...) with forcediff's keys, images (B, To, 3, H, W) in [0, 1]."""
        missing = [k for k in OBS_KEYS if k not in obs_dict]
        if missing:
            raise SchemaError(f"predict_action: obs_dict has no {missing}; expected {list(OBS_KEYS)}")
        obs = {k: image_from_float(torch.as_tensor(obs_dict[k]), k) if k in IMAGE_KEYS else
               torch.as_tensor(obs_dict[k]) for k in OBS_KEYS}
        pred = self.policy.predict_action_sequence(obs, generator=generator)
        start = self.n_obs_steps - 1
        return {"action": pred[:, start:start + self.n_action_steps], "action_pred": pred}

