"""What :class:`~forcediff.model.policy.DiffusionPolicy` refuses instead of repairing.

The policy never clamps, rescales or renormalises an input to make it fit: an impossible value
is a :class:`~forcediff.schema.SchemaError` (observations) or a ``ValueError`` (constructor
arguments) naming the key, the first offending index and its value. A caller whose data has
another convention converts it explicitly first (e.g. ``image / 255`` for a float image in
[0, 255], ``q / q.norm()`` for a quaternion it knows to be a scaled rotation).

Conventions checked here:

* the policy's own ``camera`` key is uint8 (every byte is possible); float images (the LeRobot
  and Diffusion Policy layouts) are checked where they are converted,
  :func:`forcediff.adapters.check_float_image`.
* ``tcp_pose`` quaternions (x, y, z, w) have unit norm within :data:`forcediff.schema.QUAT_NORM_TOLERANCE`
  (the tolerance the replay buffer applies when an episode is written).
* a batch holds at least one observation history.
* the sampler's ``ddim_eta`` is finite and in [0, 1], and the process' sizes are positive.
"""

from __future__ import annotations

import math
import numbers

import torch

from forcediff.schema import POSE_QUAT, QUAT_NORM_TOLERANCE, SchemaError


def check_batch_size(batch: int, context: str) -> None:
    """Refuse an empty batch (B = 0): there is nothing to predict, and the networks fail deep
    inside a convolution on it."""
    if batch < 1:
        raise SchemaError(f"{context}: batch size {batch}; give at least one observation history (B >= 1)")


def check_quaternions(tcp_pose: torch.Tensor, context: str) -> None:
    """Refuse ``tcp_pose`` (..., 7) whose quaternion part's norm differs from 1 by more than
    :data:`QUAT_NORM_TOLERANCE`. NaN/inf pass here (a NaN norm is no comparison): the value
    range check (:func:`forcediff.schema.check_values`) names them."""
    q = tcp_pose[..., POSE_QUAT].detach().to(torch.float64)
    err = (torch.linalg.vector_norm(q, dim=-1) - 1.0).abs()
    err = torch.where(torch.isfinite(err), err, torch.zeros_like(err))
    worst = float(err.max()) if err.numel() else 0.0
    if worst > QUAT_NORM_TOLERANCE:
        idx = tuple(int(i) for i in torch.nonzero(err > QUAT_NORM_TOLERANCE)[0])
        norm = float(torch.linalg.vector_norm(q[idx]))
        raise SchemaError(f"{context}'tcp_pose'[{', '.join(map(str, idx))}] has a quaternion of norm "
                          f"{norm:.6g}; a unit quaternion (x, y, z, w) is expected, within "
                          f"{QUAT_NORM_TOLERANCE:g} (normalise it explicitly if it is a scaled rotation)")


def check_sampling_values(num_train_timesteps, num_inference_steps, ddim_eta) -> None:
    """Refuse diffusion settings no sampler can run: ``num_train_timesteps`` < 1,
    ``num_inference_steps`` outside [1, num_train_timesteps], ``ddim_eta`` non-finite or
    outside [0, 1] (0 = deterministic DDIM, 1 = DDPM-like noise), each named."""
    for name, v in (("num_train_timesteps", num_train_timesteps),
                    ("num_inference_steps", num_inference_steps)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
            raise ValueError(f"policy.{name}={v!r} must be an integer >= 1")
    if num_inference_steps > num_train_timesteps:
        raise ValueError(f"num_inference_steps={num_inference_steps} must be in [1, num_train_timesteps="
                         f"{num_train_timesteps}]")
    if isinstance(ddim_eta, bool) or not isinstance(ddim_eta, numbers.Real) or not math.isfinite(ddim_eta) \
            or not 0.0 <= ddim_eta <= 1.0:
        raise ValueError(f"policy.ddim_eta={ddim_eta!r} must be a finite number in [0, 1] "
                         "(0 = deterministic DDIM)")
