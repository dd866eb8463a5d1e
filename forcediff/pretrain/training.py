"""Multi-task regression training of one encoder on simulator labels, resumable.

The encoder is the policy's own (:class:`forcediff.model.vision.ResNet18Encoder`, GroupNorm,
average pool, built with the arguments :class:`forcediff.model.obs_encoder.ObsEncoder` gives
it) with one linear head on its 512-d feature. Inputs are prepared as the policy prepares them:
camera frames /255, area-resized to ``camera_resize``, centre-cropped to ``crop_size`` (in
training too unless ``random_crop``: a random crop shifts the view by up to (resize - crop) / 2
pixels, 3 of 64 at the desk geometry, about 4° of the camera's 80° field of view or 12 mm across
at the target's median distance, 0.18 m, which a fixed target-offset label cannot follow);
tactile forces -> the 20 x 5 tactile image in [-1, 1] (:func:`forcediff.tactile.tactile_image_torch`).

Heads and losses (regression targets standardised by the training labels' mean and std; a
masked term averages over its valid samples):

* camera: ``visible`` (1 logit, BCE), ``target_xy`` (2, MSE where visible), ``target_yaw``
  (cos 4θ, sin 4θ of the box's relative yaw, MSE where visible and a box), ``corridor`` and
  ``nearest`` (1 each, MSE);
* tactile: ``side`` (4 logits, cross-entropy), ``normal`` (2), ``shear`` (4), ``location``
  (4, MSE where that side is in contact).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from forcediff.model.vision import ResNet18Encoder, crop_images
from forcediff.tactile import TACTILE_IMAGE_SHAPE, tactile_image_torch

CAMERA_OUT = {"visible": 1, "target_xy": 2, "target_yaw": 2, "corridor": 1, "nearest": 1}
TACTILE_OUT = {"side": 4, "normal": 2, "shear": 4, "location": 4}


class EncoderWithHead(nn.Module):
    """The policy's encoder + a linear head: (N, 3, H, W) inputs -> (N, sum of head sizes)."""

    def __init__(self, encoder: str, crop_size=(58, 58), tactile_upsample=None, random_crop: bool = False):
        super().__init__()
        self.kind = encoder
        self.random_crop = bool(random_crop)
        if encoder == "camera":
            self.encoder = ResNet18Encoder(tuple(crop_size), "avg", 32, False, None, "unit", None, True)
            self.outputs = CAMERA_OUT
        else:
            self.encoder = ResNet18Encoder(TACTILE_IMAGE_SHAPE[:2], "avg", 32, False, None, "symmetric",
                                           tactile_upsample, True, allow_autocast=False)
            self.outputs = TACTILE_OUT
        self.crop_size = tuple(int(v) for v in crop_size)
        self.head = nn.Linear(self.encoder.feature_dim, sum(self.outputs.values()))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.kind == "camera":
            x = crop_images(x.float(), self.crop_size, random=self.training and self.random_crop)
        out, i = {}, 0
        y = self.head(self.encoder(x))
        for k, n in self.outputs.items():
            out[k] = y[:, i:i + n]
            i += n
        return out


def camera_inputs(frames: np.ndarray, resize) -> torch.Tensor:
    """(N, 128, 128, 3) uint8 -> (N, 3, H, W) float16 in [0, 1], area-resized as the policy does."""
    out = []
    for s in range(0, len(frames), 512):
        x = torch.from_numpy(frames[s:s + 512]).permute(0, 3, 1, 2).float() / 255.0
        if resize:
            x = F.interpolate(x, size=tuple(resize), mode="area")
        out.append(x.half())
    return torch.cat(out)


def tactile_inputs(forces: np.ndarray) -> torch.Tensor:
    """(N, 2, 49, 3) N -> (N, 3, 20, 5) float32 in [-1, 1] (the policy's tactile image)."""
    img = tactile_image_torch(torch.from_numpy(np.asarray(forces, np.float32)))
    return (img.float() / 127.5 - 1.0).permute(0, 3, 1, 2).contiguous()


def camera_targets(labels: dict) -> dict[str, np.ndarray]:
    """Label arrays -> the heads' raw targets and masks (see the module docstring)."""
    vis = labels["visible"].astype(bool)
    yaw = labels["target_yaw"].astype(np.float64)
    box = np.isfinite(yaw)
    yaw = np.where(box, yaw, 0.0)
    return {"visible": vis.astype(np.float32)[:, None], "target_xy": labels["target_xy"].astype(np.float32),
            "target_yaw": np.stack([np.cos(4 * yaw), np.sin(4 * yaw)], -1).astype(np.float32),
            "corridor": labels["corridor"].astype(np.float32)[:, None],
            "nearest": labels["nearest"].astype(np.float32)[:, None],
            "mask_target_xy": vis, "mask_target_yaw": vis & box}


def tactile_targets(labels: dict) -> dict[str, np.ndarray]:
    loc = labels["location"].reshape(len(labels["side"]), 4)
    ok = np.isfinite(loc)
    return {"side": labels["side"].astype(np.int64), "normal": labels["normal"].astype(np.float32),
            "shear": labels["shear"].reshape(-1, 4).astype(np.float32),
            "location": np.where(ok, loc, 0.0).astype(np.float32), "mask_location": ok}


REGRESSION = {"camera": ("target_xy", "target_yaw", "corridor", "nearest"),
              "tactile": ("normal", "shear", "location")}


def label_stats(targets: dict, kind: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per regression head: (mean, std >= 1e-3) over its valid training samples."""
    out = {}
    for k in REGRESSION[kind]:
        y = targets[k]
        m = targets.get(f"mask_{k}")
        if m is None:
            m = np.ones_like(y, bool)
        elif m.ndim == 1:
            m = np.repeat(m[:, None], y.shape[1], 1)
        mean = np.array([y[m[:, j], j].mean() if m[:, j].any() else 0.0 for j in range(y.shape[1])])
        std = np.array([y[m[:, j], j].std() if m[:, j].any() else 1.0 for j in range(y.shape[1])])
        out[k] = (mean.astype(np.float32), np.maximum(std, 1e-3).astype(np.float32))
    return out


def multitask_loss(out: dict, batch: dict, stats: dict, kind: str) -> torch.Tensor:
    """Classification + standardised masked regression (see the module docstring)."""
    if kind == "camera":
        loss = F.binary_cross_entropy_with_logits(out["visible"], batch["visible"])
    else:
        loss = F.cross_entropy(out["side"], batch["side"])
    for k in REGRESSION[kind]:
        mean, std = (torch.as_tensor(v) for v in stats[k])
        err = ((out[k] - (batch[k] - mean) / std) ** 2)
        m = batch.get(f"mask_{k}")
        if m is None:
            loss = loss + err.mean()
            continue
        m = (m if m.dim() == 2 else m[:, None].expand_as(err)).float()
        loss = loss + (err * m).sum() / m.sum().clamp_min(1.0)
    return loss


def predictions(model: EncoderWithHead, x: torch.Tensor, stats: dict, batch_size: int = 256) -> dict:
    """Un-standardised predictions of ``model`` (eval mode) on inputs ``x``: head -> (N, n)."""
    model.eval()
    parts: dict[str, list] = {k: [] for k in model.outputs}
    with torch.no_grad():
        for s in range(0, len(x), batch_size):
            out = model(x[s:s + batch_size].float())
            for k, v in out.items():
                if k in stats:
                    mean, std = (torch.as_tensor(a) for a in stats[k])
                    v = v * std + mean
                parts[k].append(v)
    model.train()
    return {k: torch.cat(v).numpy() for k, v in parts.items()}


def camera_errors(pred: dict, labels: dict) -> dict[str, float]:
    """Held-out camera label errors: visibility accuracy; medians where visible of the target's
    lateral (y) and depth (x) offset errors (mm) and of the box yaw error (deg, modulo 90);
    corridor and nearest-obstacle median absolute errors (mm)."""
    vis = labels["visible"].astype(bool)
    err = np.abs(pred["target_xy"] - labels["target_xy"]) * 1e3
    yaw_pred = np.arctan2(pred["target_yaw"][:, 1], pred["target_yaw"][:, 0]) / 4
    yaw = labels["target_yaw"]
    box = vis & np.isfinite(yaw)
    dyaw = np.abs((yaw_pred - np.nan_to_num(yaw) + math.pi / 4) % (math.pi / 2) - math.pi / 4)
    def med(a):
        return (float(np.median(a)) if len(a) else float("nan"))
    return {"n_frames": int(len(vis)), "n_visible": int(vis.sum()),
            "visibility_accuracy": float(((pred["visible"][:, 0] > 0) == vis).mean()),
            "target_lateral_mm_median": med(err[vis, 1]), "target_depth_mm_median": med(err[vis, 0]),
            "target_lateral_mm_p90": float(np.percentile(err[vis, 1], 90)) if vis.any() else float("nan"),
            "target_yaw_deg_median": med(np.degrees(dyaw[box])),
            "corridor_mm_median": med(np.abs(pred["corridor"][:, 0] - labels["corridor"]) * 1e3),
            "nearest_mm_median": med(np.abs(pred["nearest"][:, 0] - labels["nearest"]) * 1e3)}


def side_scores(pred_side: np.ndarray, side: np.ndarray) -> dict[str, float]:
    """Accuracy and balanced accuracy (the mean of the per-class recalls over the classes present)
    of predicted contact sides (N,) against labels (N,), 0..3."""
    recalls = [float((pred_side[side == c] == c).mean()) for c in range(4) if (side == c).any()]
    return {"accuracy": float((pred_side == side).mean()),
            "balanced_accuracy": float(np.mean(recalls)) if recalls else float("nan")}


def tactile_errors(pred: dict, labels: dict) -> dict[str, float]:
    """Held-out tactile label errors: side accuracy and balanced accuracy (4 classes) and the
    majority class's accuracy; normal and shear force mean absolute error (N) over the sides in
    contact, and the normal force's median absolute error there; location error (taxels) there."""
    side = labels["side"]
    touch = np.stack([(side & 1) > 0, (side & 2) > 0], -1)
    shear = labels["shear"].reshape(-1, 2, 2)
    loc = labels["location"].reshape(-1, 2, 2)

    def mean(a):
        return (float(np.mean(a)) if a.size else float("nan"))
    scores = side_scores(pred["side"].argmax(-1), side)
    normal_err = np.abs(pred["normal"] - labels["normal"])[touch]
    loc_err = np.abs(pred["location"].reshape(-1, 2, 2) - np.nan_to_num(loc))[touch]
    return {"n_samples": int(len(side)), "n_contact_sides": int(touch.sum()),
            "side_accuracy": scores["accuracy"], "side_balanced_accuracy": scores["balanced_accuracy"],
            "side_majority_accuracy": float(np.bincount(side, minlength=4).max() / max(1, len(side))),
            "normal_N_mae": mean(normal_err),
            "normal_N_median_abs": float(np.median(normal_err)) if normal_err.size else float("nan"),
            "shear_N_mae": mean(np.abs(pred["shear"].reshape(-1, 2, 2) - shear)[touch]),
            "location_taxels_mae": mean(loc_err)}


def save_state(path: Path, model, opt, step: int, stats: dict) -> None:
    """The resumable training state (plain tensors and values: ``torch.load(weights_only=True)``)."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": int(step),
                "rng": torch.get_rng_state(),
                "stats": {k: [torch.from_numpy(a) for a in v] for k, v in stats.items()}}, tmp)
    tmp.replace(path)


def train_encoder(model: EncoderWithHead, x: torch.Tensor, targets: dict, stats: dict, steps: int,
                  batch_size: int, lr: float, state_path: Path, save_every: int, seed: int,
                  progress: bool = True) -> int:
    """AdamW (cosine decay) on random batches of ``x`` until ``steps``, resuming from
    ``state_path`` when it exists and saving it every ``save_every`` steps and at the end.
    Returns the steps done."""
    from tqdm.auto import tqdm

    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4, fused=True)   # one kernel
    step = 0
    if state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        torch.set_rng_state(st["rng"])
    else:
        torch.manual_seed(seed)
    tt = {k: torch.from_numpy(v) for k, v in targets.items()}
    model.train()
    bar = tqdm(range(step, steps), initial=step, total=steps, desc=f"{model.kind} encoder",
               disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + math.cos(math.pi * step / max(1, steps)))
        idx = torch.randint(0, len(x), (batch_size,))
        loss = multitask_loss(model(x[idx].float()), {k: v[idx] for k, v in tt.items()}, stats, model.kind)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if (step + 1) % save_every == 0:
            save_state(state_path, model, opt, step + 1, stats)
    save_state(state_path, model, opt, int(steps), stats)
    return int(steps)
