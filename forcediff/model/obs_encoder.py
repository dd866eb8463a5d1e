"""Observation encoder: camera ResNet-18, tactile ResNet-18, low-dim vector, modality masks.

Per observation frame the feature is ``[camera (512), tactile (512), low-dim (14 or MLP)]``;
the features of the ``n_obs_steps`` frames are concatenated into the diffusion head's global
condition, (B, n_obs_steps * frame_dim).

Modality masks (:mod:`forcediff.modalities`, the paper's ablations): a hidden modality's
*normalised* input (the wrench vector, the tactile image) is replaced by zeros in
:meth:`ObsEncoder.apply_masks` — the one place, used by training and inference alike — before
its encoder; the architecture is the same in all four ablations, so they differ only in what
they see.

Modality dropout (``training.modality_dropout``): :func:`draw_visible` draws a per-sample mask
that :meth:`ObsEncoder.apply_masks` applies on top of the built one; an encoder built with
``mask_input=True`` appends each sample's applied mask (one 0/1 value per maskable modality,
:data:`forcediff.modalities.MASKABLE` order) to every frame's feature, so the network knows
which inputs are real.

Frozen encoders (``freeze_camera``, ``freeze_tactile``; :mod:`forcediff.model.frozen`): the
encoder does not train and the camera crop is one of ``frozen_crops`` fixed crops; a batch may
then carry the encoder's cached features (``camera_feature`` (B, T, K, D), ``tactile_feature``
(B, T, D)) in place of the images, and :meth:`ObsEncoder.forward` looks them up. A hidden
tactile input's feature is the encoder's output on the zero image, as when it runs.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn

from forcediff.modalities import MASKABLE, check_dropout, check_modalities
from forcediff.model.frozen import (
    CAMERA_FEATURE,
    TACTILE_FEATURE,
    crop_at,
    draw_crop_index,
    fixed_crop_offsets,
    freeze,
)
from forcediff.model.vision import ResNet18Encoder, crop_images
from forcediff.schema import CAMERA_SIZE, OBS_FIELDS
from forcediff.tactile import TACTILE_IMAGE_SHAPE

LOWDIM_DIM = OBS_FIELDS["tcp_pose"].shape[0] + OBS_FIELDS["wrench"].shape[0] + OBS_FIELDS["pressure"].shape[0]
"""7 (tcp_pose) + 6 (wrench) + 1 (binary pressure) = 14."""


def draw_visible(p, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor | None:
    """Per-sample modality dropout: (batch_size, len(MASKABLE)) bool, true = visible; sample b
    hides modality k (column ``MASKABLE.index(k)``) when ``u[b, k] < p[k]``, u uniform from one
    ``torch.rand((batch_size, len(MASKABLE)), generator=generator)`` draw on the CPU (the
    global generator when None). ``p``: :func:`forcediff.modalities.check_dropout`'s input;
    None when dropout is off (nothing is drawn, so the RNG stream is untouched)."""
    p = check_dropout(p)
    if p is None:
        return None
    u = torch.rand((int(batch_size), len(MASKABLE)), generator=generator)
    return u >= torch.tensor([p[k] for k in MASKABLE])


class ObsEncoder(nn.Module):
    """Normalised observations -> global condition.

    Args:
        modalities: which force modalities are visible, ``{"wrench": bool, "tactile": bool}``.
        n_obs_steps: frames per condition (2).
        crop_size: (H, W) camera crop; random in training, centred in evaluation (≈ 0.9 x 128).
        camera_pool, num_keypoints: pooling of the camera ResNet (``"avg"`` -> 512-d).
        camera_pretrained, camera_pretrained_path: ``False``, ``"imagenet"`` or ``"sim"`` weights
            and their file (see forcediff.model.vision).
        use_tactile_encoder: build the tactile ResNet-18 (False: camera + low-dim only).
        tactile_pool: pooling of the tactile ResNet (``"avg"``).
        tactile_pretrained, tactile_pretrained_path: as for the camera.
        tactile_upsample: None, or (H, W) to upsample the 20x5 image to before its ResNet.
        lowdim_mlp: hidden sizes of an optional MLP (Linear + Mish) on the 14-d low-dim vector;
            empty/None = the normalised vector itself.
        channels_last: channels-last ResNets.
        mask_input: append each sample's applied mask (len(MASKABLE) values in {0, 1}) to every
            frame's feature (the modality-dropout policy).
        freeze_camera, freeze_tactile: the encoder does not train (see the module docstring).
        frozen_crops: K fixed camera crops of a frozen camera encoder (1: the centre crop).
        camera_init, tactile_init: the record of an earlier pretrained load (build without a file).
    """

    def __init__(self, modalities, n_obs_steps: int = 2, crop_size=(116, 116), camera_pool: str = "avg",
                 num_keypoints: int = 32, camera_pretrained: bool = False,
                 camera_pretrained_path: str | None = None, use_tactile_encoder: bool = True,
                 tactile_pool: str = "avg", tactile_pretrained: bool = False,
                 tactile_pretrained_path: str | None = None, tactile_upsample=None, lowdim_mlp=None,
                 channels_last: bool = True, camera_resize=None, mask_input: bool = False,
                 freeze_camera: bool = False, freeze_tactile: bool = False, frozen_crops: int = 1,
                 camera_init=None, tactile_init=None):
        super().__init__()
        self.mask_input = bool(mask_input)
        self.modalities = check_modalities(modalities)
        self.n_obs_steps = int(n_obs_steps)
        self.camera_resize = None if camera_resize is None else tuple(int(v) for v in camera_resize)
        if self.camera_resize is not None and (
                len(self.camera_resize) != 2 or not all(0 < v <= CAMERA_SIZE for v in self.camera_resize)):
            raise ValueError(f"camera_resize must be null or (H, W) within the {CAMERA_SIZE}x{CAMERA_SIZE} "
                             f"camera image, got {list(camera_resize)}")
        image = self.camera_resize or (CAMERA_SIZE, CAMERA_SIZE)
        self.crop_size = tuple(int(v) for v in crop_size)
        if len(self.crop_size) != 2 or not all(0 < v <= m for v, m in zip(self.crop_size, image)):
            raise ValueError(f"crop_size must be (H, W) within the {image[0]}x{image[1]} camera image "
                             f"(after camera_resize), got {list(crop_size)}")
        self.camera = ResNet18Encoder(self.crop_size, camera_pool, num_keypoints, camera_pretrained,
                                      camera_pretrained_path, "unit", None, channels_last, name="camera",
                                      geometry={"camera_resize": self.camera_resize,
                                                "crop_size": self.crop_size},
                                      init=camera_init)
        self.tactile = None
        if use_tactile_encoder:
            self.tactile = ResNet18Encoder(TACTILE_IMAGE_SHAPE[:2], tactile_pool, num_keypoints,
                                           tactile_pretrained, tactile_pretrained_path, "symmetric",
                                           tactile_upsample, channels_last, allow_autocast=False,
                                           name="tactile", geometry={"tactile_upsample": tactile_upsample},
                                           init=tactile_init)
        self.freeze_camera = bool(freeze_camera)
        self.freeze_tactile = bool(freeze_tactile) and self.tactile is not None
        self.frozen_crops = int(frozen_crops)
        self.register_buffer("crop_offsets", fixed_crop_offsets(image, self.crop_size, self.frozen_crops),
                             persistent=False)
        if self.freeze_camera:
            freeze(self.camera)
        if self.freeze_tactile:
            freeze(self.tactile)
        layers, width = [], LOWDIM_DIM
        for hdim in (lowdim_mlp or []):
            layers += [nn.Linear(width, int(hdim)), nn.Mish()]
            width = int(hdim)
        self.lowdim = nn.Sequential(*layers)
        self.frame_dim = (self.camera.feature_dim + (self.tactile.feature_dim if self.tactile else 0) + width
                          + (len(MASKABLE) if self.mask_input else 0))
        self.output_dim = self.n_obs_steps * self.frame_dim

    def applied_mask(self, batch_size: int, modalities: dict[str, bool] | None = None,
                     visible: torch.Tensor | None = None, device=None) -> torch.Tensor:
        """(B, len(MASKABLE)) bool, true = visible: ``modalities`` (else the built mask) and, when
        given, the per-sample ``visible`` of modality dropout (:func:`draw_visible`)."""
        mask = self.modalities if modalities is None else modalities
        out = torch.tensor([mask[k] for k in MASKABLE], device=device).expand(int(batch_size), -1)
        return out if visible is None else out & visible.to(device=device, dtype=torch.bool)

    def apply_masks(self, nobs: dict[str, torch.Tensor], modalities: dict[str, bool] | None = None,
                    visible: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Zero the normalised input of every hidden modality (the one place masks are
        applied): hidden in ``modalities`` when given (a validated mask,
        :func:`forcediff.modalities.combine`), else in the mask the encoder was built with, and,
        when ``visible`` (B, len(MASKABLE)) bool is given, in the samples where it is false
        (modality dropout; those samples' inputs are replaced by zeros, not multiplied)."""
        mask = self.modalities if modalities is None else modalities
        out = dict(nobs)
        for i, k in enumerate(MASKABLE):
            if not mask[k]:
                out[k] = torch.zeros_like(nobs[k])
            elif visible is not None:
                keep = visible[:, i].to(nobs[k].device).reshape(-1, *([1] * (nobs[k].dim() - 1)))
                out[k] = torch.where(keep, nobs[k], torch.zeros_like(nobs[k]))
        return out

    def forward(self, nobs: dict[str, torch.Tensor], modalities: dict[str, bool] | None = None,
                visible: torch.Tensor | None = None) -> torch.Tensor:
        """Encode normalised frames.

        Args:
            nobs: ``camera`` (B, T, 3, H, W) in [0, 1]; ``tactile`` (B, T, 3, 20, 5) in [-1, 1];
                ``tcp_pose`` (B, T, 7), ``wrench`` (B, T, 6), ``pressure`` (B, T, 1) normalised.
            modalities: the mask to apply instead of the built one (see :meth:`apply_masks`).
            visible: (B, len(MASKABLE)) bool per-sample dropout mask on top (training only).
        Returns:
            (B, T * frame_dim) global condition, float32.
        """
        nobs = self.apply_masks(nobs, modalities, visible)
        b, t = nobs["tcp_pose"].shape[:2]
        feats = [self.camera_features(nobs)]
        if self.tactile is not None:
            feats.append(self.tactile_features(nobs, modalities, visible))
        low = torch.cat([nobs["tcp_pose"], nobs["wrench"], nobs["pressure"]], dim=-1).flatten(0, 1)
        feats.append(self.lowdim(low.to(feats[0].dtype)).float())
        if self.mask_input:   # the applied mask, the same for every frame of a sample
            applied = self.applied_mask(b, modalities, visible, device=low.device)
            feats.append(applied.float().repeat_interleave(t, dim=0))
        return torch.cat(feats, dim=-1).reshape(b, t * self.frame_dim)

    def train(self, mode: bool = True) -> "ObsEncoder":
        """As ``nn.Module.train``; a frozen encoder stays in eval mode (BatchNorm statistics fixed)."""
        super().train(mode)
        for frozen, enc in ((self.freeze_camera, self.camera), (self.freeze_tactile, self.tactile)):
            if frozen:
                enc.eval()
        return self

    def resize_camera(self, cam: torch.Tensor) -> torch.Tensor:
        """(N, 3, 128, 128) in [0, 1] -> (N, 3, H, W) after ``camera_resize`` (area averaging)."""
        if self.camera_resize is None:
            return cam
        return F.interpolate(cam, size=self.camera_resize, mode="area")   # exact block means

    def camera_features(self, nobs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B * T, D) camera features: the cached ones when the batch has them (frozen encoder),
        else the encoder on the resized, cropped images (random crop in training; with a frozen
        encoder one of its fixed crops, no autograd)."""
        if not self.freeze_camera:
            cam = self.resize_camera(nobs["camera"].flatten(0, 1))
            return self.camera(crop_images(cam, self.crop_size, random=self.training))
        n = nobs["tcp_pose"].shape[0] * nobs["tcp_pose"].shape[1]
        k = draw_crop_index(n, self.frozen_crops, self.training)
        cached = nobs.get(CAMERA_FEATURE)
        if cached is not None:
            f = cached.flatten(0, 1)
            if f.dim() != 3 or f.shape[1] != self.frozen_crops or f.shape[2] != self.camera.feature_dim:
                raise ValueError(f"batch key '{CAMERA_FEATURE}': shape {tuple(cached.shape)}, expected "
                                 f"(B, T, {self.frozen_crops}, {self.camera.feature_dim})")
            return f[torch.arange(n, device=f.device), k.to(f.device)].float()
        with torch.no_grad():
            cam = self.resize_camera(nobs["camera"].flatten(0, 1))
            offsets = self.crop_offsets[k.to(self.crop_offsets.device)]
            return self.camera(crop_at(cam, offsets, self.crop_size))

    def tactile_features(self, nobs: dict[str, torch.Tensor], modalities=None, visible=None) -> torch.Tensor:
        """(B * T, D) tactile features: cached when the batch has them (frozen encoder; a hidden
        sample takes the encoder's feature of the zero image), else the encoder."""
        cached = nobs.get(TACTILE_FEATURE) if self.freeze_tactile else None
        if cached is None:
            with torch.no_grad() if self.freeze_tactile else contextlib.nullcontext():
                return self.tactile(nobs["tactile"].flatten(0, 1))
        b, t = cached.shape[:2]
        f = cached.flatten(0, 1).float()
        shown = self.applied_mask(b, modalities, visible, device=f.device)[:, MASKABLE.index("tactile")]
        if bool(shown.all()):
            return f
        with torch.no_grad():
            zero = self.tactile(torch.zeros(1, *nobs["tactile"].shape[2:], device=f.device))
        return torch.where(shown.repeat_interleave(t)[:, None], f, zero)
