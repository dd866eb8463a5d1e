"""DiffusionPolicy: the paper's force-informed Diffusion Policy (Chi et al.), in one file.

Inputs are the raw schema tensors (``forcediff.schema``), the same for training and inference:

====================  ===================================  =====================================
key                   shape, dtype                         what the policy does with it
====================  ===================================  =====================================
``camera``            (B, To, 128, 128, 3) uint8           /255, random (train) / centre crop
``tactile``           (B, To, 2, 49, 3) float N            tactile image 20x5 (paper §III.B), [-1, 1]
``wrench``            (B, To, 6) float N, N·m              'limits' normalised
``tcp_pose``          (B, To, 7) float m + quat xyzw       canonical quaternion, normalised
``pressure``          (B, To, 1) float kPa                 binary grasp (< −6.9 kPa), {−1, 1}
``action``            (B, horizon, 8) float (training)     normalised, the diffusion target
====================  ===================================  =====================================

To = n_obs_steps = 2, horizon = 16, predicted from the first observation frame. The input
pipeline has one place: :meth:`normalize_obs` checks the raw tensors against the schema
(:func:`forcediff.schema.validate_obs_batch`), derives the tactile image and the binary
pressure and normalises (the normaliser is a submodule, so it travels in ``state_dict``);
modality masks are then applied in :meth:`ObsEncoder.apply_masks`. ``predict_action``
returns the n_action_steps = 8 actions that start at the current step (horizon indices
n_obs_steps − 1 … n_obs_steps + 6, as Diffusion Policy executes), with unit quaternions in the
canonical hemisphere and the gripper in {0, 1}.

Sampling defaults to DDIM with 10 steps (``scheduler="ddpm"``, ``num_inference_steps=100`` for
ancestral DDPM). :meth:`DiffusionPolicy.compile_networks` optionally compiles the encoder and
the U-Net in place with ``torch.compile``. Speed: ``inference_dtype="bfloat16"`` keeps
persistent bf16 copies of the U-Net weights (halving the bytes streamed per denoising step, the
batch-1 bottleneck) and runs the ResNets under bf16 autocast; ``inference_dtype="int8"`` keeps
per-output-channel int8 copies instead (a quarter of the fp32 bytes; the encoders stay fp32).
The FiLM parameters of all steps are computed before the loop, and the loop itself never
synchronises with the device.
``train_bf16=True`` runs the networks of ``compute_loss`` under bf16 autocast (the loss in fp32).

The policy is built from one typed config, ``DiffusionPolicy(config)`` with a
:class:`~forcediff.model.policy_config.DiffusionPolicyConfig` (every setting, its type, its
checks; Hydra's schema of the ``policy`` group), kept as :attr:`DiffusionPolicy.config`: what a
checkpoint's policy block and an export's ``config.json`` store (``dataclasses.asdict``).
``DiffusionPolicy(modalities, **fields)`` is short for ``DiffusionPolicy(DiffusionPolicyConfig(
modalities, **fields))``. The policy saves and loads its own pickle-free files
(``save_pretrained`` / ``from_pretrained``, :mod:`forcediff.model.export`). :data:`PRESETS` holds
a small (tests, smoke runs) and the paper-scale configuration.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from forcediff.adapters import LeRobotActionQueue
from forcediff.data.aux_target import AUX_TARGET_KEY as AUX_LABEL_KEY
from forcediff.data.aux_target import AUX_VALID_KEY
from forcediff.data.normalizer import Normalizer
from forcediff.modalities import combine
from forcediff.model.export import HubPretrained
from forcediff.model.frozen import split_cached
from forcediff.model.obs_encoder import ObsEncoder, draw_visible
from forcediff.model.policy_checks import check_batch_size, check_quaternions
from forcediff.model.policy_config import INFERENCE_DTYPE_NAMES, AuxTargetConfig, DiffusionPolicyConfig
from forcediff.model.pretrained import encoder_init
from forcediff.model.schedulers import DDIMScheduler, DDPMScheduler, Generators, make_scheduler, randn
from forcediff.model.unet import ConditionalUnet1D
from forcediff.schema import (
    ACTION_DIM,
    ACTION_GRIPPER,
    ACTION_KEY,
    ACTION_POS,
    ACTION_QUAT,
    OBS_KEYS,
    VALUE_RANGES,
    SchemaError,
    binary_pressure,
    canonicalize_quat,
    check_values,
    validate_obs_batch,
)
from forcediff.tactile import tactile_image_torch

AUX_TARGET_DIM = 2
"""The auxiliary label: the target's (x, y) relative to the TCP in its horizontal frame."""
INFERENCE_DTYPES = dict(zip(INFERENCE_DTYPE_NAMES, (None, torch.bfloat16, torch.int8)))
"""``inference_dtype`` name -> the dtype of the U-Net's inference weight copies (None: fp32)."""
RELATIVE_COMPONENTS: dict[str, slice] = {"relative": ACTION_POS, "relative_xy": slice(ACTION_POS.start, 2)}
"""The action components each relative ``action_position``
(:data:`~forcediff.model.policy_config.ACTION_POSITIONS`) takes relative to the TCP."""

PRESETS: dict[str, dict] = {
    # tests and smoke runs: full ResNet-18 encoders (same structure), a narrow U-Net
    "small": {"down_dims": [32, 64, 128], "crop_size": [116, 116]},
    # the paper's scale (Diffusion Policy's image U-Net)
    "paper": {"down_dims": [512, 1024, 2048], "crop_size": [116, 116]},
}
"""Named policy configurations (merge with ``modalities`` and any override)."""


def make_policy(preset: str, modalities, **overrides) -> "DiffusionPolicy":
    """Build a :class:`DiffusionPolicy` from :data:`PRESETS` ``preset`` plus overrides."""
    if preset not in PRESETS:
        raise ValueError(f"policy preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return DiffusionPolicy(DiffusionPolicyConfig(modalities, **{**PRESETS[preset], **overrides}))


class DiffusionPolicy(LeRobotActionQueue, HubPretrained, nn.Module):
    """Observation-conditioned DDPM over 16-step action chunks.

    Args:
        config: every setting (:class:`~forcediff.model.policy_config.DiffusionPolicyConfig`),
            or the ``modalities`` mask ``{"wrench": bool, "tactile": bool}`` (true = visible)
            with the other settings as keywords.
        fields: settings that replace the config's (or fill it, given a mask).

    Raises:
        ValueError: an unknown, mistyped or impossible setting, naming ``policy.<key>``.
    """

    config_class = DiffusionPolicyConfig
    """What a stored policy block is read with (:func:`forcediff.model.export.policy_from_block`)."""

    def __init__(self, config: DiffusionPolicyConfig | dict | None = None, **fields):
        super().__init__()
        if config is None:                                       # DiffusionPolicy(modalities=..., ...)
            config = DiffusionPolicyConfig(**fields)
        elif not isinstance(config, DiffusionPolicyConfig):      # DiffusionPolicy(modalities, **fields)
            config = DiffusionPolicyConfig(config, **fields)
        elif fields:
            config = dataclasses.replace(config, **fields)
        c = copy.deepcopy(config)
        self.modalities = dict(c.modalities)
        self.n_obs_steps, self.horizon, self.n_action_steps = c.n_obs_steps, c.horizon, c.n_action_steps
        self.action_position = c.action_position
        self.normalizer = Normalizer()
        self.obs_encoder = ObsEncoder(
            self.modalities, c.n_obs_steps, c.crop_size, c.camera_pool, c.num_keypoints, c.camera_pretrained,
            c.camera_pretrained_path, c.use_tactile_encoder, c.tactile_pool, c.tactile_pretrained,
            c.tactile_pretrained_path, c.tactile_upsample_size if c.use_tactile_upsample else None,
            c.lowdim_mlp, c.channels_last, c.camera_resize, c.mask_input, c.freeze_camera, c.freeze_tactile,
            c.frozen_crops, c.camera_init, c.tactile_init)
        self.config: DiffusionPolicyConfig = dataclasses.replace(c, **encoder_init(self.obs_encoder))
        """The settings, with the records of the weights the encoders started from (stored in
        checkpoints and exports)."""
        self.mask_input = c.mask_input
        self.unet = ConditionalUnet1D(ACTION_DIM, self.obs_encoder.output_dim, c.down_dims, c.kernel_size,
                                      c.n_groups, c.step_embed_dim)
        process = dict(num_train_timesteps=c.num_train_timesteps, beta_schedule=c.beta_schedule,
                       clip_sample=c.clip_sample, prediction_type=c.prediction_type)
        self.noise_scheduler = DDPMScheduler(**process)
        self.sampler = make_scheduler(c.scheduler, **process)
        self.num_inference_steps, self.ddim_eta = c.num_inference_steps, c.ddim_eta
        self.train_bf16 = c.train_bf16
        self.set_inference_dtype(c.inference_dtype)
        self.eval_modalities: dict[str, bool] | None = None
        """A mask chosen at evaluation time (:meth:`set_eval_modalities`); None = as trained."""
        self.aux_target = c.aux_target if c.aux_target is not None else AuxTargetConfig()
        self.aux_head: nn.Module | None = None
        if self.aux_target.enabled:   # built last: the other modules' initialisation is unchanged
            self.aux_head = aux_head(self.obs_encoder.camera.feature_dim, self.aux_target.hidden)
            # the label's transform, label_net = (label - aux_center) / aux_scale (m, (2,) each);
            # set from the training labels by set_aux_label_stats when ``standardize``
            self.register_buffer("aux_center", torch.zeros(AUX_TARGET_DIM))
            self.register_buffer("aux_scale", torch.full((AUX_TARGET_DIM,), self.aux_target.scale))

    # ------------------------------------------------------------------ setup
    def set_aux_label_stats(self, labels, valid) -> None:
        """Fit the auxiliary label's transform to the training labels (``aux_target.standardize``):
        ``aux_center`` = the mean and ``aux_scale`` = the standard deviation (>= 1 mm) of the
        valid ``labels`` per component, so depth (tens of cm) and lateral offset (cm) weigh
        alike in the loss. ``labels`` (N, 2) m, ``valid`` (N,) bool. No-op when the head is off
        or ``standardize`` is false (the label is then divided by ``aux_target.scale``)."""
        if self.aux_head is None or not self.aux_target.standardize:
            return
        center, scale = aux_label_stats(labels, valid)
        self.aux_center.copy_(center.to(self.aux_center))
        self.aux_scale.copy_(scale.to(self.aux_scale))

    def set_normalizer(self, normalizer: Normalizer) -> None:
        """Copy a fitted :class:`Normalizer`'s tensors into the policy's own (keeps the device)."""
        self.normalizer.range_eps = normalizer.range_eps
        self.normalizer.load_state_dict(normalizer.state_dict())

    def set_inference_dtype(self, dtype: str) -> None:
        """``"float32"``, ``"bfloat16"`` or ``"int8"`` for :meth:`predict_action` (training is
        unaffected)."""
        if dtype not in INFERENCE_DTYPES:
            raise ValueError(f"inference_dtype must be one of {list(INFERENCE_DTYPES)}, got {dtype!r}")
        self.inference_dtype = dtype
        self.unet.set_inference_dtype(INFERENCE_DTYPES[dtype])

    def set_eval_modalities(self, modalities) -> None:
        """Hide modalities at inference on top of the trained mask
        (:func:`forcediff.modalities.combine`: visible only where both say visible); ``None``
        restores the trained mask. Training (:meth:`compute_loss`) always uses the trained one."""
        self.eval_modalities = None if modalities is None else combine(self.modalities, modalities)

    def compile_networks(self, **compile_kwargs) -> "DiffusionPolicy":
        """``torch.compile`` the observation encoder and the U-Net in place (optional speed-up).

        Uses ``nn.Module.compile``, so parameter names, ``state_dict`` and checkpoints are
        unchanged; the first call of each shape (training batch, batch-1 inference) compiles
        (tens of seconds on a CPU, longer at the paper's scale), later calls reuse the graph.
        Both the training path and the bf16 inference path trace without graph breaks (the
        weight copies are validated eagerly before each denoising loop). ``compile_kwargs`` go to
        ``torch.compile`` (e.g. ``mode="max-autotune"``, ``backend="eager"`` to only trace).
        """
        self.obs_encoder.compile(**compile_kwargs)
        self.unet.compile(**compile_kwargs)
        self.compiled = True
        return self

    compiled: bool = False
    """Whether :meth:`compile_networks` was applied."""

    def release_inference_cache(self) -> None:
        """Free the U-Net's persistent bf16/int8 weight copies (rebuilt by the next such inference)."""
        self.unet.release_inference_cache()

    @property
    def visible_keys(self) -> tuple[str, ...]:
        """Observation keys :meth:`predict_action` sees: every key but the hidden force
        modalities (of the evaluation-time mask when one is set)."""
        mask = self.eval_modalities or self.modalities
        return tuple(k for k in OBS_KEYS if mask.get(k, True))

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _autocast(self, enabled: bool):
        if not enabled:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    # ------------------------------------------------------------------ inputs
    def normalize_obs(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw schema observations (B, n_obs_steps, ...) -> normalised network inputs.

        The one place the policy derives the tactile image and the binary pressure and
        normalises. Returns camera (B, To, 3, H, W) in [0, 1], tactile (B, To, 3, 20, 5) in
        [-1, 1], tcp_pose / wrench / pressure (B, To, D) on the policy's device.

        Raises:
            SchemaError: a key is missing or has the wrong shape or dtype (the key is named).
        """
        validate_obs_batch(obs, self.n_obs_steps, torch.Tensor)
        dev = self.device
        x = {k: obs[k].to(dev, non_blocking=True) for k in OBS_KEYS}
        n = self.normalizer
        return {
            "camera": n.normalize("camera", x["camera"]).permute(0, 1, 4, 2, 3),
            "tactile": n.normalize("tactile", tactile_image_torch(x["tactile"])).permute(0, 1, 4, 2, 3),
            "tcp_pose": n.normalize("tcp_pose", x["tcp_pose"]),
            "wrench": n.normalize("wrench", x["wrench"]),
            "pressure": n.normalize("pressure", binary_pressure(x["pressure"].float())),
        }

    # ------------------------------------------------------------------ action targets
    def action_target(self, action: torch.Tensor, tcp_pose: torch.Tensor) -> torch.Tensor:
        """Raw actions (B, T, 8) -> the network's un-normalised target (B, T, 8).

        ``tcp_pose`` is the raw observation history (B, n_obs_steps, 7); with
        ``action_position="relative"`` its position at the last observation step (the current
        step) is subtracted from the commanded positions (only x, y with ``"relative_xy"``).
        Identity for ``"absolute"``.
        """
        return self._shift_positions(action, tcp_pose, -1.0)

    def action_from_target(self, target: torch.Tensor, tcp_pose: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`action_target`: (B, T, 8) targets -> raw actions."""
        return self._shift_positions(target, tcp_pose, 1.0)

    def _shift_positions(self, x: torch.Tensor, tcp_pose: torch.Tensor, sign: float) -> torch.Tensor:
        """``x`` with ``sign`` x the current TCP position added to its relative components."""
        if self.action_position == "absolute":
            return x
        rel = RELATIVE_COMPONENTS[self.action_position]
        current = tcp_pose[:, self.n_obs_steps - 1, rel].to(x.device, x.dtype)
        shifted = x[..., rel] - current[:, None] if sign < 0 else x[..., rel] + current[:, None]
        return torch.cat([shifted, x[..., rel.stop:]], -1)

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: dict[str, torch.Tensor], modality_dropout=None) -> torch.Tensor:
        """Training loss of one batch (scalar float32): the denoising MSE between the U-Net
        output and ε (or x_0), plus ``aux_target.weight`` x the auxiliary loss when that is
        enabled (``compute_losses(...)["loss"]``; see :meth:`compute_losses` for the arguments)."""
        return self.compute_losses(batch, modality_dropout)["loss"]

    def compute_losses(self, batch: dict[str, torch.Tensor],
                       modality_dropout=None) -> dict[str, torch.Tensor]:
        """The training loss and its parts.

        Args:
            batch: the raw observation keys (B, n_obs_steps, ...) and ``action`` (B, horizon, 8);
                with ``aux_target`` enabled also ``aux_target`` (B, n_obs_steps, 2) m and
                ``aux_target_valid`` (B, n_obs_steps) bool (:mod:`forcediff.data.aux_target`).
            modality_dropout: ``{"wrench": p, "tactile": p}``: hide each visible modality of each
                sample with probability p (:func:`~forcediff.model.obs_encoder.draw_visible`,
                from the global CPU generator after the noise and timesteps); None or zeros =
                the trained mask for every sample (nothing extra is drawn).
        Returns:
            ``{"loss": total, "diffusion_loss": MSE}`` scalar float32 tensors, and
            ``"aux_loss"`` (the unweighted masked MSE of :func:`aux_target_loss`) when
            ``aux_target`` is enabled; ``loss = diffusion_loss + weight * aux_loss``.
        """
        batch, cached = split_cached(batch)   # frozen encoders' cached features (model.frozen)
        nobs = {**self.normalize_obs(batch), **{k: v.to(self.device) for k, v in cached.items()}}
        if ACTION_KEY not in batch:
            raise SchemaError(f"compute_loss: batch has no key '{ACTION_KEY}' "
                              f"(B, {self.horizon}, {ACTION_DIM})")
        action = batch[ACTION_KEY]
        b = nobs["tcp_pose"].shape[0]
        if tuple(action.shape) != (b, self.horizon, ACTION_DIM) or not action.is_floating_point():
            raise SchemaError(f"key '{ACTION_KEY}': shape {tuple(action.shape)} {action.dtype}, "
                              f"expected float ({b}, {self.horizon}, {ACTION_DIM})")
        if self.aux_head is not None:
            check_aux_batch(batch)
        naction = self.normalizer.normalize(
            ACTION_KEY, self.action_target(action.to(self.device), batch["tcp_pose"]))
        noise = torch.randn_like(naction)
        t = torch.randint(0, self.noise_scheduler.num_train_timesteps, (b,), device=naction.device)
        noisy = self.noise_scheduler.add_noise(naction, noise, t)
        visible = draw_visible(modality_dropout, b)
        with self._autocast(self.train_bf16):
            cond = self.obs_encoder(nobs, visible=visible)
            pred = self.unet(noisy, t, cond)
            if self.aux_head is not None:   # the camera feature of the current observation step
                feat = cond.reshape(b, self.n_obs_steps, -1)[:, -1, :self.obs_encoder.camera.feature_dim]
                aux_pred = self.aux_head(feat)
        target = self.noise_scheduler.training_target(naction, noise, t)
        diffusion = F.mse_loss(pred.float(), target)
        if self.aux_head is None:
            return {"loss": diffusion, "diffusion_loss": diffusion}
        last = self.n_obs_steps - 1
        label = batch[AUX_LABEL_KEY][:, last].to(self.device, torch.float32)
        label = (label - self.aux_center) / self.aux_scale
        aux = aux_target_loss(aux_pred.float(), label, batch[AUX_VALID_KEY][:, last].to(self.device))
        return {"loss": diffusion + self.aux_target.weight * aux, "diffusion_loss": diffusion,
                "aux_loss": aux}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def conditional_sample(self, cond: torch.Tensor, generator: Generators = None) -> torch.Tensor:
        """Run the sampler from N(0, I) to a normalised action sequence (B, horizon, 8).

        ``generator``: one for the batch or one per row (:func:`forcediff.model.schedulers.randn`).
        """
        b, dev = cond.shape[0], cond.device
        self.sampler.set_timesteps(self.num_inference_steps)
        steps = self.sampler.timesteps.tolist()
        x = randn((b, self.horizon, ACTION_DIM), generator, dev)
        if self.compiled:   # a compiled U-Net cannot validate its weight copies inside the graph
            self.unet.refresh_inference_cache()
        film = self.unet.film_params(torch.tensor(steps, device=dev), cond)   # all steps at once
        extra = {"eta": self.ddim_eta} if isinstance(self.sampler, DDIMScheduler) else {}
        for k, t in enumerate(steps):
            out = self.unet(x, None, None, film=[f[k] for f in film])
            x = self.sampler.step(out, t, x, generator=generator, **extra).prev_sample
        return x

    @torch.no_grad()
    def predict_action(self, obs: dict[str, torch.Tensor], generator: Generators = None) -> torch.Tensor:
        """Sample an action chunk for a batch of observation histories.

        Args:
            obs: raw schema observations, each (B, n_obs_steps, ...) (see the module docstring).
            generator: torch.Generator for the sampling noise (same seed -> same actions), or
                one per batch row (row b's noise then depends only on generator b).
        Returns:
            (B, n_action_steps, 8) float32 actions [x, y, z, qx, qy, qz, qw, g] from the current
            step on: unit quaternions in the canonical hemisphere, gripper in {0, 1}.
        Raises:
            SchemaError: a key is missing or misshapen, the batch is empty, a *visible* input is
                NaN/inf or outside its possible range (:data:`forcediff.schema.VALUE_RANGES`), or a
                ``tcp_pose`` quaternion is not unit
                (:data:`~forcediff.schema.QUAT_NORM_TOLERANCE`), naming the key.
                Hidden (masked) modalities may hold anything: their normalised input is
                replaced, not multiplied, so it never reaches the networks.
        """
        start = self.n_obs_steps - 1
        return self.predict_action_sequence(obs, generator)[:, start:start + self.n_action_steps]

    @torch.no_grad()
    def predict_action_sequence(self, obs: dict[str, torch.Tensor],
                                generator: torch.Generator | None = None) -> torch.Tensor:
        """The whole sampled horizon behind :meth:`predict_action`: (B, horizon, 8) actions
        from the first observation step on (Diffusion Policy's ``action_pred``), post-processed
        the same way; ``predict_action`` is its slice from step ``n_obs_steps - 1``."""
        check_batch_size(validate_obs_batch(obs, self.n_obs_steps, torch.Tensor), "predict_action")
        check_quaternions(obs["tcp_pose"], "predict_action: visible input ")
        check_visible_values(obs, self.visible_keys)
        nobs = self.normalize_obs(obs)
        with self._autocast(self.inference_dtype == "bfloat16"):
            cond = self.obs_encoder(nobs, self.eval_modalities).float()
        naction = self.conditional_sample(cond, generator)
        action = self.action_from_target(self.normalizer.unnormalize(ACTION_KEY, naction), obs["tcp_pose"])
        quat = action[..., ACTION_QUAT]
        quat = canonicalize_quat(quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-8))
        grip = (action[..., ACTION_GRIPPER:ACTION_GRIPPER + 1] > 0.5).to(action.dtype)
        return torch.cat([action[..., :ACTION_QUAT.start], quat, grip], dim=-1)


def aux_head(feature_dim: int, hidden: int) -> nn.Module:
    """The auxiliary target head: camera feature (B, feature_dim) -> (B, 2) label, one hidden layer."""
    return nn.Sequential(nn.Linear(feature_dim, hidden), nn.Mish(), nn.Linear(hidden, AUX_TARGET_DIM))


def check_aux_batch(batch: dict[str, torch.Tensor]) -> None:
    """Raise :class:`SchemaError` naming the privileged label key a batch lacks (``aux_target`` on)."""
    for key in (AUX_LABEL_KEY, AUX_VALID_KEY):
        if key not in batch:
            raise SchemaError(f"compute_loss: policy.aux_target is enabled but the batch has no "
                              f"key '{key}' (the dataset's privileged target labels)")


def aux_label_stats(labels, valid) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean and the standard deviation (>= 1 mm) per component of the valid auxiliary labels,
    (2,) float64 each; ``labels`` (N, 2) m, ``valid`` (N,) bool. Raises ValueError with fewer
    than 2 valid labels."""
    keep = torch.as_tensor(np.asarray(valid, bool))
    lab = torch.as_tensor(np.asarray(labels), dtype=torch.float64)[keep]
    if lab.shape[0] < 2:
        raise ValueError(f"policy.aux_target.standardize: need >= 2 valid labels, got {lab.shape[0]}")
    return lab.mean(dim=0), lab.std(dim=0).clamp_min(1e-3)


def aux_target_loss(pred: torch.Tensor, label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Masked MSE: the mean over the valid samples of the mean squared error over the label's
    components; (B, D) ``pred`` and ``label``, (B,) bool ``valid``. 0 (still differentiable)
    when no sample is valid."""
    w = valid.to(pred.dtype)
    per = ((pred - label) ** 2).mean(dim=-1)
    return (per * w).sum() / w.sum().clamp_min(1.0)


def check_visible_values(obs: dict[str, torch.Tensor], keys) -> None:
    """Raise :class:`SchemaError` naming the first of ``keys`` whose values in ``obs`` are
    NaN/inf or outside :data:`forcediff.schema.VALUE_RANGES` (:func:`~forcediff.schema.check_values`
    on a CPU copy of each checked key: one device transfer per key)."""
    checked = [k for k in keys if k in VALUE_RANGES]
    check_values({k: obs[k].detach().to("cpu", torch.float64).numpy() for k in checked}, checked,
                 context="predict_action: visible input ")

