"""A training run's checkpoints: what ``latest.pt`` / ``best.pt`` hold and when they are
written, the pickle-free best export, an exact resume from ``latest.pt`` and a start from
another run's weights (``training.init_from``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from forcediff.workspace.checkpoint import (
    CheckpointError,
    link_checkpoint,
    load_checkpoint,
    load_policy,
    remove_stale_temp,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from forcediff.workspace.distributed import Dist
from forcediff.workspace.resume import reconcile_best
from forcediff.workspace.run_context import log
from forcediff.workspace.training_run import BEST, BEST_EXPORT, CHECKPOINT_DIR, LATEST, TrainingRun
from forcediff.workspace.wandb_logger import WandbLogger


def load_for_resume(run_dir: Path, cfg: DictConfig, dist: Dist) -> tuple[dict, dict]:
    """Read ``run_dir/checkpoints/latest.pt`` for ``resume=true`` (temp files of an interrupted
    save removed first) and check this config against the stored one
    (:func:`forcediff.workspace.resume.check_resumed_config`); returns the checkpoint and the
    allowed changes ``{key: [old, new]}`` (logged)."""
    from forcediff.workspace.checkpoint import stored_config
    from forcediff.workspace.resume import check_resumed_config

    ckpt_dir = run_dir / CHECKPOINT_DIR
    latest = ckpt_dir / LATEST
    if dist.is_main:
        for p in remove_stale_temp(latest) + remove_stale_temp(ckpt_dir / BEST):
            log(f"resume: removed {p.name}, left by a save that was interrupted")
    if not latest.exists():
        raise CheckpointError(f"resume=true but {latest} does not exist; give the run to continue "
                              "with run_dir=PATH (its checkpoints/latest.pt is read)")
    ck = load_checkpoint(latest, map_location=dist.device)
    changed = check_resumed_config(stored_config(ck, latest), OmegaConf.to_container(cfg, resolve=True),
                                   str(latest))
    for k, (old, new) in changed.items():
        log(f"resume: {k} changes from {old!r} to {new!r} (recorded in the checkpoint and summary.json)",
            dist.rank)
    return ck, changed


def resume_run(run: TrainingRun) -> None:
    """Continue ``checkpoints/latest.pt`` exactly: weights, EMA, optimiser, schedule, progress,
    sampler position and every rank's RNG state (or reseed when the world size changed)."""
    dist, latest, ck = run.dist, run.ckpt_dir / LATEST, run.resumed
    if dict(ck["modalities"]) != run.modalities:
        raise CheckpointError(f"resume: {latest} was trained with modalities {dict(ck['modalities'])}, "
                              f"this run asks for {run.modalities} (+ablation={run.name})")
    try:
        run.policy.load_state_dict(ck["model"])
    except RuntimeError as err:
        raise CheckpointError(f"resume: the weights in {latest} do not fit the policy this config "
                              f"builds: {str(err).splitlines()[0][:300]}") from err
    if run.ema is not None and ck.get("ema_model") is not None:
        run.ema.averaged_model.load_state_dict(ck["ema_model"])
        run.ema.load_state_dict(ck["ema_state"])
    run.optimizer.load_state_dict(ck["optimizer"])
    run.scheduler.load_state_dict(ck["lr_scheduler"])
    prog = ck["progress"]
    run.epoch0, run.global_step = int(prog["epoch"]), int(prog["global_step"])
    run.best_val = float(prog["best_val_loss"])
    run.history = [dict(h) for h in prog.get("history", [])]
    wall = prog.get("training_wall_s", None if run.epoch0 else 0.0)
    run.earlier_wall_s = None if wall is None else float(wall)
    run.wandb_id = ck.get("wandb_run_id")
    if "sampler" in prog:
        try:
            run.batches.load_state_dict(prog["sampler"])  # same windows, batch size and world size
        except (ValueError, KeyError) as err:
            raise CheckpointError(f"resume: the sampler position in {latest} does not fit this run's data: "
                                  f"{err}") from None
    if dist.is_main:
        reconcile_best(run.ckpt_dir, ck, BEST, BEST_EXPORT, LATEST,
                       lambda path, best: export_best(load_policy(path), run.ckpt_dir / BEST_EXPORT, run.cfg,
                                                      best), log)
    rngs = ck["rng"]
    if len(rngs) == dist.world_size:
        set_rng_state(rngs[dist.rank])
    else:
        log(f"resume: checkpoint has RNG states of {len(rngs)} ranks, this run has "
            f"{dist.world_size}: reseeding (not bit-exact)", dist.rank)
        torch.manual_seed(run.c.seed + 7919 * (dist.rank + 1) + run.epoch0)
    run.resumed = None   # its tensors are loaded: do not hold a second copy while training
    log(f"resumed from {latest} at epoch {run.epoch0} (step {run.global_step})", dist.rank)


def init_from(run: TrainingRun, path: Path) -> None:
    """``training.init_from``: the weights (EMA weights of a ``.pt`` or an export) and the
    normaliser of ``path`` become this new run's starting point, for the trained and the EMA
    copy alike; the optimiser, schedule and step count start afresh. The path is in the run's
    saved config."""
    from forcediff.workspace.export import load_policy

    source = load_policy(path, device=run.dist.device)
    if dict(getattr(source, "modalities", {})) != run.modalities:
        raise CheckpointError(f"training.init_from: {path} was trained with modalities "
                              f"{dict(source.modalities)}, this run asks for {run.modalities} "
                              f"(+ablation={run.name})")
    try:
        run.policy.load_state_dict(source.state_dict())
    except RuntimeError as err:
        raise CheckpointError(f"training.init_from: the weights in {path} do not fit the policy this "
                              f"config builds: {str(err).splitlines()[0][:300]}") from err
    if run.ema is not None:
        run.ema.averaged_model.load_state_dict(source.state_dict())
    run.normalizer.load_state_dict(source.normalizer.state_dict())
    log(f"initialised from {path} (its weights and normaliser)", run.dist.rank)


def checkpoint_payload(run: TrainingRun, epoch: int, metrics: dict[str, float], rngs: list,
                       wandb_run_id: str | None) -> dict:
    """What ``latest.pt`` / ``best.pt`` hold after ``epoch`` epochs (plain data only)."""
    from forcediff.model.pretrained import encoder_records

    ema = run.ema
    return {
        "config_yaml": run.resolved_yaml, "modalities": run.modalities,
        "model": run.policy.state_dict(),
        "ema_model": ema.averaged_model.state_dict() if ema is not None else None,
        "ema_state": ema.state_dict() if ema is not None else None,
        "normalizer": run.normalizer.state_dict(),
        "optimizer": run.optimizer.state_dict(), "lr_scheduler": run.scheduler.state_dict(),
        "shapes": shape_metadata(run.policy), "rng": rngs,
        "encoder_init": encoder_records(run.policy),
        "progress": {"epoch": epoch + 1, "global_step": run.global_step, "best_val_loss": run.best_val,
                     "sampler": {**run.batches.state_dict(), "epoch": epoch + 1, "position": 0},
                     "history": [dict(h) for h in run.history], "training_wall_s": run.training_wall_s(),
                     "resumes": run.resumes},
        "metrics": {k: float(v) for k, v in metrics.items()},
        "forcediff_version": forcediff_version(), "torch_version": str(torch.__version__),
        "wandb_run_id": wandb_run_id,
        "dataset": {"path": str(run.data_path), "train_episodes": run.train_eps, "val_episodes": run.val_eps,
                    "content_id": run.dataset_id},
    }


def save_checkpoints(run: TrainingRun, epoch: int, metrics: dict[str, float], logger: WandbLogger,
                      want_latest: bool, improved: bool) -> None:
    """``latest`` (when due), ``best`` (when the validation loss improved; a link to latest
    when both are written) and the pickle-free best export; the RNG states come from every rank."""
    rngs = run.dist.all_gather_object(rng_state())
    if not run.dist.is_main:
        return
    payload = checkpoint_payload(run, epoch, metrics, rngs, logger.run_id)
    ckpt_dir = run.ckpt_dir
    if want_latest:
        save_checkpoint(payload, ckpt_dir / LATEST)
    if improved and want_latest:
        link_checkpoint(ckpt_dir / LATEST, ckpt_dir / BEST)  # same bytes, written once
    elif improved:
        save_checkpoint(payload, ckpt_dir / BEST)
    if improved:
        export_best(run.eval_policy, ckpt_dir / BEST_EXPORT, run.cfg, payload)


def export_best(policy, path: Path, cfg: DictConfig, payload: dict) -> Path:
    """Write the best policy as an export folder (float32, the training task's env block and
    the epoch / step / validation loss as provenance)."""
    from forcediff.workspace.export import save_policy

    env = OmegaConf.select(cfg, "task.env")
    env = OmegaConf.to_container(env, resolve=True) if env is not None else None
    prog = payload["progress"]
    weights = "ema" if payload.get("ema_model") is not None else "model"
    return save_policy(policy, path, env=env, weights=weights,
                       source={"epoch": prog["epoch"], "global_step": prog["global_step"],
                               "val_loss": float(prog["best_val_loss"]), "run_dir": str(path.parent.parent)})


def shape_metadata(policy) -> dict[str, Any]:
    from forcediff.schema import ALL_FIELDS, HORIZON, N_ACTION_STEPS, N_OBS_STEPS

    return {"fields": {k: list(f.shape) for k, f in ALL_FIELDS.items()},
            "horizon": int(getattr(policy, "horizon", HORIZON)),
            "n_obs_steps": int(getattr(policy, "n_obs_steps", N_OBS_STEPS)),
            "n_action_steps": int(getattr(policy, "n_action_steps", N_ACTION_STEPS))}


def forcediff_version() -> str:
    from forcediff.version import __version__

    return __version__
