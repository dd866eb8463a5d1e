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

The constructor takes plain values only (ints, floats, bools, strings, lists, dicts) so that a
Hydra ``_target_: forcediff.model.policy.DiffusionPolicy`` block builds it and a checkpoint can
store :attr:`DiffusionPolicy.config`. :data:`PRESETS` holds a small (tests, smoke runs) and
the paper-scale configuration.
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from forcediff.adapters import HubPretrained, LeRobotActionQueue
from forcediff.data.aux_target import AUX_TARGET_KEY as AUX_LABEL_KEY
from forcediff.data.aux_target import AUX_VALID_KEY
from forcediff.data.normalizer import Normalizer
from forcediff.modalities import check_modalities, combine
from forcediff.model.frozen import split_cached
from forcediff.model.obs_encoder import ObsEncoder, draw_visible
from forcediff.model.policy_checks import check_batch_size, check_quaternions, check_sampling_values
from forcediff.model.pretrained import encoder_init
from forcediff.model.schedulers import DDIMScheduler, DDPMScheduler, Generators, make_scheduler, randn
from forcediff.model.unet import ConditionalUnet1D
from forcediff.schema import (
    ACTION_DIM,
    ACTION_GRIPPER,
    ACTION_KEY,
    ACTION_POS,
    ACTION_QUAT,
    HORIZON,
    N_ACTION_STEPS,
    N_OBS_STEPS,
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
AUX_TARGET_DEFAULTS: dict = {"enabled": False, "weight": 0.1, "scale": 0.1, "standardize": True,
                             "hidden": 128}
"""``aux_target`` defaults: off; weight of the auxiliary loss; label scale (m: without
``standardize`` labels are divided by it, so 0.1 m -> 1); ``standardize``: centre and scale each
label component by the training labels' mean and standard deviation instead
(:meth:`DiffusionUnetPolicy.set_aux_label_stats`); hidden width of the head's MLP."""
INFERENCE_DTYPES = {"float32": None, "bfloat16": torch.bfloat16, "int8": torch.int8}
"""``inference_dtype`` name -> the dtype of the U-Net's inference weight copies (None: fp32)."""
ACTION_POSITIONS: tuple[str, ...] = ("absolute", "relative", "relative_xy")
"""How the network's target holds the commanded TCP position: ``absolute`` (the paper: the
cabinet-frame position), ``relative`` (minus the current measured TCP position, i.e. the
position part of ``tcp_pose`` at the last observation step; added back in ``predict_action``)
or ``relative_xy`` (x and y relative, the height absolute: a height that is nearly always
constant keeps its anchor instead of adding each chunk's error to the last). Orientation and
gripper stay absolute either way; ``predict_action`` returns absolute poses."""
RELATIVE_COMPONENTS: dict[str, slice] = {"relative": ACTION_POS, "relative_xy": slice(ACTION_POS.start, 2)}
"""The action components each relative ``action_position`` takes relative to the TCP."""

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
    return DiffusionPolicy(modalities=modalities, **{**PRESETS[preset], **overrides})


class DiffusionPolicy(LeRobotActionQueue, HubPretrained, nn.Module):
    """Observation-conditioned DDPM over 16-step action chunks.

    Args:
        modalities: ``{"wrench": bool, "tactile": bool}``, true = visible (hidden -> zeros).
        n_obs_steps, horizon, n_action_steps: 2, 16, 8 (n_action_steps ≤ horizon − n_obs_steps + 1).
        down_dims, kernel_size, n_groups, step_embed_dim: the ConditionalUnet1D.
        crop_size: [H, W] camera crop (default ≈ 0.9 x 128; of the resized image with camera_resize).
        camera_resize: null, or [H, W] the 128 x 128 camera image is resized to (area
            averaging) before the crop: a cheaper camera encoder for CPU-only training.
        camera_pool, num_keypoints, camera_pretrained, camera_pretrained_path: camera ResNet-18.
        use_tactile_encoder, tactile_pool, tactile_pretrained, tactile_pretrained_path: tactile ResNet-18.
        use_tactile_upsample, tactile_upsample_size: upsample the 20x5 image (nearest) first
            (off by default, the paper's variant; see forcediff.model.vision).
        lowdim_mlp: hidden sizes of an MLP on the 14-d low-dim vector (None: concatenated as is).
        num_train_timesteps, beta_schedule, clip_sample, prediction_type: the diffusion process.
        scheduler: ``"ddim"`` (default) or ``"ddpm"`` sampler for ``predict_action``.
        num_inference_steps: sampler steps (10).
        ddim_eta: DDIM stochasticity in [0, 1] (0 = deterministic); impossible sampling values
            are refused (:func:`~forcediff.model.policy_checks.check_sampling_values`).
        action_position: see :data:`ACTION_POSITIONS` (the normaliser is fitted on the targets
            :meth:`action_target` makes, so its range is that of the chosen representation).
        inference_dtype: ``"float32"``, ``"bfloat16"`` (persistent bf16 U-Net weights + autocast
            encoders in ``predict_action``) or ``"int8"`` (persistent int8 U-Net weights, weight
            only: see :class:`~forcediff.model.quant.Int8Matrix`; fp32 encoders).
        train_bf16: bf16 autocast for the networks in ``compute_loss``.
        channels_last: channels-last ResNets.
        mask_input: the network sees the applied modality mask (two 0/1 features per
            observation step in the global condition; see :class:`ObsEncoder`): the
            modality-dropout policy (``+ablation=dropout``). Off for the paper's four policies.
        aux_target: the auxiliary target-localisation loss (training only), ``{"enabled": bool,
            "weight": float, "scale": m, "standardize": bool, "hidden": int}``
            (:data:`AUX_TARGET_DEFAULTS`; None = off): an MLP head on the camera feature of the
            current observation step predicts the target's position relative to the TCP
            (``batch["aux_target"]``, standardised per component or divided by ``scale``), and
            ``weight`` x its masked MSE is added to the diffusion loss
            (:meth:`compute_losses`). The head is built only when enabled, is never used by
            ``predict_action``, and travels in ``state_dict`` (an export with it loads and runs).
        freeze_camera, freeze_tactile, frozen_crops: frozen encoders, whose features training may
            read from a cache (:mod:`forcediff.model.frozen`).
        camera_init, tactile_init: set by the policy itself (in :attr:`config`) to the record of
            the pretrained weights its encoders started from (``{"kind", "path", "digest"}``, None
            when random); a policy built with them reads no weight file (its weights come from
            the state dict loaded next: how exports rebuild).
    """

    def __init__(self, modalities, n_obs_steps: int = N_OBS_STEPS, horizon: int = HORIZON,
                 n_action_steps: int = N_ACTION_STEPS, down_dims=(512, 1024, 2048), kernel_size: int = 5,
                 n_groups: int = 8, step_embed_dim: int = 128, crop_size=(116, 116),
                 camera_pool: str = "avg", num_keypoints: int = 32, camera_pretrained: bool = False,
                 camera_pretrained_path: str | None = None, use_tactile_encoder: bool = True,
                 tactile_pool: str = "avg", tactile_pretrained: bool = False,
                 tactile_pretrained_path: str | None = None, use_tactile_upsample: bool = False,
                 tactile_upsample_size=(80, 20), lowdim_mlp=None, num_train_timesteps: int = 100,
                 beta_schedule: str = "squaredcos_cap_v2", clip_sample: bool = True,
                 prediction_type: str = "epsilon", scheduler: str = "ddim", num_inference_steps: int = 10,
                 ddim_eta: float = 0.0, inference_dtype: str = "float32", train_bf16: bool = False,
                 channels_last: bool = True, action_position: str = "absolute", camera_resize=None,
                 mask_input: bool = False, aux_target=None, freeze_camera: bool = False,
                 freeze_tactile: bool = False, frozen_crops: int = 1, camera_init=None, tactile_init=None):
        super().__init__()
        args = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        self.modalities = check_modalities(modalities)
        args["modalities"] = dict(self.modalities)
        self.config = copy.deepcopy(_plain(args))
        """The constructor arguments as plain values (what a checkpoint stores)."""
        self.n_obs_steps, self.horizon = int(n_obs_steps), int(horizon)
        self.n_action_steps = int(n_action_steps)
        if self.n_obs_steps < 1 or self.horizon < 1 or self.n_action_steps < 1:
            raise ValueError("n_obs_steps, horizon and n_action_steps must be >= 1, got "
                             f"{n_obs_steps}, {horizon}, {n_action_steps}")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(f"n_action_steps={n_action_steps} must be <= horizon - n_obs_steps + 1 = "
                             f"{self.horizon - self.n_obs_steps + 1}")
        multiple = 2 ** (len(down_dims) - 1)
        if self.horizon % multiple:
            raise ValueError(f"horizon={horizon} must be a multiple of {multiple} for "
                             f"down_dims={list(down_dims)}")
        if action_position not in ACTION_POSITIONS:
            raise ValueError(f"action_position must be one of {list(ACTION_POSITIONS)}, "
                             f"got {action_position!r}")
        self.action_position = action_position
        if inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(f"inference_dtype must be one of {list(INFERENCE_DTYPES)}, "
                             f"got {inference_dtype!r}")
        check_sampling_values(num_train_timesteps, num_inference_steps, ddim_eta)
        self.normalizer = Normalizer()
        self.obs_encoder = ObsEncoder(
            self.modalities, self.n_obs_steps, crop_size, camera_pool, num_keypoints, camera_pretrained,
            camera_pretrained_path, use_tactile_encoder, tactile_pool, tactile_pretrained,
            tactile_pretrained_path, tactile_upsample_size if use_tactile_upsample else None, lowdim_mlp,
            channels_last, camera_resize, mask_input, freeze_camera, freeze_tactile, frozen_crops,
            camera_init, tactile_init)
        self.config.update(encoder_init(self.obs_encoder))   # which weights the encoders started from
        self.mask_input = bool(mask_input)
        self.unet = ConditionalUnet1D(ACTION_DIM, self.obs_encoder.output_dim, down_dims, kernel_size,
                                      n_groups, step_embed_dim)
        process = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule,
                       clip_sample=clip_sample, prediction_type=prediction_type)
        self.noise_scheduler = DDPMScheduler(**process)
        self.sampler = make_scheduler(scheduler, **process)
        self.num_inference_steps = int(num_inference_steps)
        self.ddim_eta = float(ddim_eta)
        self.train_bf16 = bool(train_bf16)
        self.set_inference_dtype(inference_dtype)
        self.eval_modalities: dict[str, bool] | None = None
        """A mask chosen at evaluation time (:meth:`set_eval_modalities`); None = as trained."""
        self.aux_target = check_aux_target(aux_target)
        self.aux_head: nn.Module | None = None
        if self.aux_target["enabled"]:   # built last: the other modules' initialisation is unchanged
            hidden = self.aux_target["hidden"]
            self.aux_head = nn.Sequential(nn.Linear(self.obs_encoder.camera.feature_dim, hidden), nn.Mish(),
                                          nn.Linear(hidden, AUX_TARGET_DIM))
            # the label's transform, label_net = (label - aux_center) / aux_scale (m, (2,) each);
            # set from the training labels by set_aux_label_stats when ``standardize``
            self.register_buffer("aux_center", torch.zeros(AUX_TARGET_DIM))
            self.register_buffer("aux_scale", torch.full((AUX_TARGET_DIM,), self.aux_target["scale"]))

    # ------------------------------------------------------------------ setup
    def set_aux_label_stats(self, labels, valid) -> None:
        """Fit the auxiliary label's transform to the training labels (``aux_target.standardize``):
        ``aux_center`` = the mean and ``aux_scale`` = the standard deviation (>= 1 mm) of the
        valid ``labels`` per component, so depth (tens of cm) and lateral offset (cm) weigh
        alike in the loss. ``labels`` (N, 2) m, ``valid`` (N,) bool. No-op when the head is off
        or ``standardize`` is false (the label is then divided by ``aux_target.scale``)."""
        if self.aux_head is None or not self.aux_target["standardize"]:
            return
        keep = torch.as_tensor(np.asarray(valid, bool))
        lab = torch.as_tensor(np.asarray(labels), dtype=torch.float64)[keep]
        if lab.shape[0] < 2:
            raise ValueError(f"policy.aux_target.standardize: need >= 2 valid labels, got {lab.shape[0]}")
        self.aux_center.copy_(lab.mean(dim=0).to(self.aux_center))
        self.aux_scale.copy_(lab.std(dim=0).clamp_min(1e-3).to(self.aux_scale))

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
        if self.action_position == "absolute":
            return action
        rel = RELATIVE_COMPONENTS[self.action_position]
        current = tcp_pose[:, self.n_obs_steps - 1, rel].to(action.device, action.dtype)
        return torch.cat([action[..., rel] - current[:, None], action[..., rel.stop:]], -1)

    def action_from_target(self, target: torch.Tensor, tcp_pose: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`action_target`: (B, T, 8) targets -> raw actions."""
        if self.action_position == "absolute":
            return target
        rel = RELATIVE_COMPONENTS[self.action_position]
        current = tcp_pose[:, self.n_obs_steps - 1, rel].to(target.device, target.dtype)
        return torch.cat([target[..., rel] + current[:, None], target[..., rel.stop:]], -1)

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
            for key in (AUX_LABEL_KEY, AUX_VALID_KEY):
                if key not in batch:
                    raise SchemaError(f"compute_loss: policy.aux_target is enabled but the batch has no "
                                      f"key '{key}' (the dataset's privileged target labels)")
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
        return {"loss": diffusion + self.aux_target["weight"] * aux, "diffusion_loss": diffusion,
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


def check_aux_target(cfg) -> dict:
    """``aux_target`` block -> ``{"enabled", "weight", "scale", "standardize", "hidden"}`` (missing keys from
    :data:`AUX_TARGET_DEFAULTS`; None = off). Raises ValueError naming a bad key or value."""
    cfg = dict(cfg or {})
    unknown = sorted(set(cfg) - set(AUX_TARGET_DEFAULTS))
    if unknown:
        raise ValueError(f"policy.aux_target: unknown key(s) {unknown}; known: {sorted(AUX_TARGET_DEFAULTS)}")
    out = {**AUX_TARGET_DEFAULTS, **cfg}
    out = {"enabled": bool(out["enabled"]), "weight": float(out["weight"]), "scale": float(out["scale"]),
           "standardize": bool(out["standardize"]), "hidden": int(out["hidden"])}
    if out["weight"] < 0 or out["scale"] <= 0 or out["hidden"] < 1:
        raise ValueError(f"policy.aux_target: need weight >= 0, scale > 0 and hidden >= 1, got {out}")
    return out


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


def _plain(v):
    """Tuples -> lists, recursively (plain values for configs and checkpoints)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v
