"""DDPM and DDIM noise schedulers in plain PyTorch, with a diffusers-shaped interface.

Both follow Ho et al. (DDPM) and Song et al. (DDIM) exactly as ``diffusers`` implements them
with these settings (the ones Diffusion Policy uses; the tests compare against diffusers 0.43):
``beta_schedule="squaredcos_cap_v2"`` (or ``"linear"``), ``clip_sample=True`` with range 1,
``variance_type="fixed_small"`` (DDPM), ``set_alpha_to_one=True`` (DDIM), ``steps_offset=0``,
``timestep_spacing="leading"``, thresholding off.

Usage mirrors diffusers::

    sched = DDIMScheduler(num_train_timesteps=100)
    noisy = sched.add_noise(x0, eps, t)                # training
    sched.set_timesteps(10)                             # inference: [90, 80, ..., 0]
    for t in sched.timesteps.tolist():
        x = sched.step(model(x, t), t, x).prev_sample

``step`` takes ``timestep`` as a Python int (or 0-d tensor) and computes its coefficients on
the host from a float64 copy of the schedule, so a denoising loop over ``timesteps.tolist()``
never waits on the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Union

import numpy as np
import torch

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")


@dataclass
class SchedulerOutput:
    """Result of one reverse step: x_{t-1} and the model's estimate of x_0, both like ``sample``."""

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


def make_betas(num_train_timesteps: int, beta_schedule: str = "squaredcos_cap_v2",
               beta_start: float = 1e-4, beta_end: float = 0.02, max_beta: float = 0.999) -> torch.Tensor:
    """Noise variances beta_t, t = 0 … N-1, float32 (N,).

    ``squaredcos_cap_v2`` (Nichol & Dhariwal): alpha_bar(s) = cos((s + 0.008) / 1.008 · π/2)²,
    beta_i = min(1 − alpha_bar((i+1)/N) / alpha_bar(i/N), max_beta). ``linear``: evenly spaced
    from beta_start to beta_end.
    """
    if num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
    if beta_schedule == "squaredcos_cap_v2":
        def alpha_bar(s):
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
        n = num_train_timesteps
        betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)]
        return torch.tensor(betas, dtype=torch.float32)
    if beta_schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_train_timesteps, dtype=torch.float32)
    raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")


Generators = Union[torch.Generator, Sequence[torch.Generator], None]
"""One generator for the whole batch, one per batch row (each row's noise then depends only on
its own generator, not on the batch it is in), or None (the global generator)."""


def randn(shape, generator: Generators, device, dtype=torch.float32) -> torch.Tensor:
    """Standard normal noise of ``shape`` (B, ...) on ``device``, drawn on the generator's device
    (as diffusers does). With a sequence of B generators, row b is drawn from generator b with
    shape (1, ...), exactly what a batch of one with that generator draws."""
    shape = tuple(shape)
    if generator is None or isinstance(generator, torch.Generator):
        gen_device = generator.device if generator is not None else device
        return torch.randn(shape, generator=generator, device=gen_device, dtype=dtype).to(device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a batch of {shape[0]}: give one per row")
    return torch.cat([torch.randn((1, *shape[1:]), generator=g, device=g.device, dtype=dtype).to(device)
                      for g in gens])


class _NoiseSchedule:
    """Shared forward process: betas, alphas_cumprod, add_noise, timestep spacing, x0/eps algebra."""

    def __init__(self, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 beta_start: float = 1e-4, beta_end: float = 0.02, clip_sample: bool = True,
                 clip_sample_range: float = 1.0, prediction_type: str = "epsilon"):
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
        self.num_train_timesteps = int(num_train_timesteps)
        self.beta_schedule = beta_schedule
        self.clip_sample = bool(clip_sample)
        self.clip_sample_range = float(clip_sample_range)
        self.prediction_type = prediction_type
        self.betas = make_betas(self.num_train_timesteps, beta_schedule, beta_start, beta_end)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)         # float32 (N,)
        self._acp = self.alphas_cumprod.double().tolist()                # host copy for step()
        self._device_tables: dict = {}
        self.num_inference_steps: int | None = None
        self.timesteps = torch.arange(self.num_train_timesteps - 1, -1, -1, dtype=torch.long)

    # ---------------------------------------------------------------- forward process
    def _tables(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        key = str(device)
        if key not in self._device_tables:
            acp = self.alphas_cumprod.to(device)
            self._device_tables[key] = (acp.sqrt(), (1.0 - acp).sqrt())
        return self._device_tables[key]

    def add_noise(self, original_samples: torch.Tensor, noise: torch.Tensor,
                  timesteps: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0): sqrt(ᾱ_t) x_0 + sqrt(1 − ᾱ_t) ε. timesteps: (B,) long; samples (B, ...)."""
        sqrt_acp, sqrt_1m = self._tables(original_samples.device)
        shape = (-1,) + (1,) * (original_samples.ndim - 1)
        a = sqrt_acp[timesteps].to(original_samples.dtype).reshape(shape)
        s = sqrt_1m[timesteps].to(original_samples.dtype).reshape(shape)
        return a * original_samples + s * noise

    def training_target(self, original_samples: torch.Tensor, noise: torch.Tensor,
                        timesteps: torch.Tensor) -> torch.Tensor:
        """What the network regresses for ``prediction_type``: ε, x_0 or v = sqrt(ᾱ) ε − sqrt(1−ᾱ) x_0."""
        if self.prediction_type == "epsilon":
            return noise
        if self.prediction_type == "sample":
            return original_samples
        sqrt_acp, sqrt_1m = self._tables(original_samples.device)
        shape = (-1,) + (1,) * (original_samples.ndim - 1)
        return (sqrt_acp[timesteps].reshape(shape) * noise
                - sqrt_1m[timesteps].reshape(shape) * original_samples)

    # ---------------------------------------------------------------- reverse process
    def set_timesteps(self, num_inference_steps: int, device=None) -> None:
        """``leading`` spacing: t_k = k · (N // n), k = n-1 … 0 (100/10 -> 90, 80, …, 0)."""
        n = int(num_inference_steps)
        if not 1 <= n <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps={n} must be in [1, num_train_timesteps="
                             f"{self.num_train_timesteps}]")
        self.num_inference_steps = n
        ratio = self.num_train_timesteps // n
        ts = (np.arange(0, n) * ratio).round()[::-1].copy().astype(np.int64)
        self.timesteps = torch.from_numpy(ts).to(device)

    def _step_ratio(self) -> int:
        n = self.num_inference_steps or self.num_train_timesteps
        return self.num_train_timesteps // n

    def _alpha_prev(self, prev_t: int) -> float:
        return self._acp[prev_t] if prev_t >= 0 else 1.0

    def _x0_eps(self, model_output, t: int, sample):
        """Estimate (x_0, ε) from the network output at step t."""
        a = self._acp[t]
        sa, sb = math.sqrt(a), math.sqrt(1.0 - a)
        if self.prediction_type == "epsilon":
            return (sample - sb * model_output) / sa, model_output
        if self.prediction_type == "sample":
            return model_output, (sample - sa * model_output) / sb
        return sa * sample - sb * model_output, sa * model_output + sb * sample   # v_prediction

    def _clip(self, x0):
        if self.clip_sample:
            return x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        return x0

    @staticmethod
    def _randn_like(x: torch.Tensor, generator: Generators) -> torch.Tensor:
        """Standard normal noise like ``x`` (see :func:`randn`)."""
        return randn(x.shape, generator, x.device, x.dtype)


class DDPMScheduler(_NoiseSchedule):
    """Ancestral DDPM sampler (``variance_type="fixed_small"``): x_{t-1} ~ q(x_{t-1} | x_t, x̂_0).

    Args:
        num_train_timesteps: N, diffusion steps of the forward process (100).
        beta_schedule: ``"squaredcos_cap_v2"`` (default) or ``"linear"`` (beta_start … beta_end).
        clip_sample: clip the x_0 estimate to ±clip_sample_range before the posterior (True).
        prediction_type: ``"epsilon"`` (default), ``"sample"`` or ``"v_prediction"``.
    """

    def posterior(self, model_output: torch.Tensor, timestep, sample: torch.Tensor):
        """Mean (like ``sample``), variance (float) and clipped x̂_0 of q(x_{t-1} | x_t, x̂_0)."""
        t = int(timestep)
        prev_t = t - self._step_ratio()
        a_t, a_prev = self._acp[t], self._alpha_prev(prev_t)
        b_t, b_prev = 1.0 - a_t, 1.0 - a_prev
        alpha_t = a_t / a_prev
        beta_t = 1.0 - alpha_t
        x0, _ = self._x0_eps(model_output, t, sample)
        x0 = self._clip(x0)
        mean = (math.sqrt(a_prev) * beta_t / b_t) * x0 + (math.sqrt(alpha_t) * b_prev / b_t) * sample
        variance = max(b_prev / b_t * beta_t, 1e-20)
        return mean, variance, x0

    def step(self, model_output: torch.Tensor, timestep, sample: torch.Tensor,
             generator: Generators = None) -> SchedulerOutput:
        """One ancestral step x_t -> x_{t-1}; noise drawn from ``generator`` (none at t = 0)."""
        mean, variance, x0 = self.posterior(model_output, timestep, sample)
        if int(timestep) > 0:
            mean = mean + math.sqrt(variance) * self._randn_like(model_output, generator)
        return SchedulerOutput(mean, x0)


class DDIMScheduler(_NoiseSchedule):
    """DDIM sampler (Song et al.); deterministic with ``eta=0`` (default), few steps for real time.

    Same arguments as :class:`DDPMScheduler` plus ``set_alpha_to_one``: the ᾱ used after the
    last step is 1 (True, default) or ᾱ_0.
    """

    def __init__(self, *args, set_alpha_to_one: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.set_alpha_to_one = bool(set_alpha_to_one)

    def _alpha_prev(self, prev_t: int) -> float:
        if prev_t >= 0:
            return self._acp[prev_t]
        return 1.0 if self.set_alpha_to_one else self._acp[0]

    def step(self, model_output: torch.Tensor, timestep, sample: torch.Tensor, eta: float = 0.0,
             generator: Generators = None) -> SchedulerOutput:
        """x_{t-1} = sqrt(ᾱ_prev) x̂_0 + sqrt(1 − ᾱ_prev − σ²) ε̂ (+ σ z when eta > 0)."""
        t = int(timestep)
        prev_t = t - self._step_ratio()
        a_t, a_prev = self._acp[t], self._alpha_prev(prev_t)
        x0, eps = self._x0_eps(model_output, t, sample)
        x0 = self._clip(x0)
        variance = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
        std = eta * math.sqrt(max(variance, 0.0))
        prev = math.sqrt(a_prev) * x0 + math.sqrt(max(1.0 - a_prev - std ** 2, 0.0)) * eps
        if eta > 0:
            prev = prev + std * self._randn_like(model_output, generator)
        return SchedulerOutput(prev, x0)


SCHEDULERS = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler}


def make_scheduler(kind: str, **kwargs) -> _NoiseSchedule:
    """``kind`` in {"ddpm", "ddim"} (case-insensitive) -> scheduler built with ``kwargs``."""
    try:
        cls = SCHEDULERS[kind.lower()]
    except KeyError:
        raise ValueError(f"scheduler kind must be one of {sorted(SCHEDULERS)}, got {kind!r}") from None
    return cls(**kwargs)
