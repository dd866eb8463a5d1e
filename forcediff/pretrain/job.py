"""``forcediff-pretrain`` / ``python experiments/pretrain_encoders.py``: both encoders from the
simulator, no download (config ``conf/pretrain.yaml``).

For each encoder of ``encoders`` (``camera``, ``tactile``):

1. **data**, in resumable chunks under ``work_dir`` (a chunk of scenes is one ``.npz``, written
   atomically; a rerun skips the chunks that exist): camera frames with labels
   (:mod:`forcediff.pretrain.camera_frames`) or push episodes (:mod:`forcediff.pretrain.tactile_episodes`)
   from training scenes ``train_seed(seed_offset + i)``, and as many held-out scenes again from
   ``train_seed(heldout_offset + i)`` (training seeds too, never evaluation seeds, and disjoint
   from the scenes trained on); ``camera.poses_from`` (a replay buffer) draws half of each
   scene's camera poses from its recorded TCP poses;
2. **training** (:func:`forcediff.pretrain.training.train_encoder`), resumable from
   ``work_dir/<encoder>_train.pt``;
3. **held-out label errors** and the weights file ``out_dir/<encoder>.safetensors`` + ``.json``
   (:func:`forcediff.model.pretrained.save_encoder`), which ``policy.<encoder>_pretrained=sim``
   loads.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning (read when torch loads its OpenMP runtime, so
# before the import): on a machine whose cores other jobs also use, two spinning threads ran a
# camera step 2-3x slower than one thread, sleeping ones as fast as it (docs/benchmarks.md).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from forcediff.atomic import atomic_path
from forcediff.task import train_seed  # noqa: E402

CHUNK_VERSIONS = {"camera": 1, "tactile": 2}
"""Label version of each kind's data chunks (a chunk without one is version 1); a chunk of another
version is generated again (tactile 2: contact from the peak taxel, :mod:`.tactile_episodes`)."""


def chunk_version(path: Path) -> int:
    """The label version a chunk file was written with (1 when it records none)."""
    with np.load(path, allow_pickle=False) as z:
        return int(z["version"]) if "version" in z.files else 1


def _chunk_scenes(kind: str, split: str, c: DictConfig, work: Path, start: int, n_scenes: int,
                  progress: bool) -> list[Path]:
    """Generate (or find) the chunk files of ``n_scenes`` scenes from seed index ``start``."""
    from tqdm.auto import tqdm

    from forcediff.pretrain.camera_frames import FrameRenderer
    from forcediff.pretrain.tactile_episodes import tactile_scene
    from forcediff.sim.env import CabinetEnv

    e = c[kind]
    per = int(e.scenes_per_chunk)
    paths, maker = [], None
    env_kw = {"physics": OmegaConf.to_container(c.physics, resolve=True)} if c.physics else {}
    n_obs = tuple(c.n_obstacles) if c.n_obstacles else None
    recorded = None
    if kind == "camera" and e.get("poses_from"):
        from forcediff.pretrain.camera_frames import recorded_poses

        recorded = recorded_poses(e.poses_from)
    bar = tqdm(total=n_scenes, desc=f"{kind} {split} scenes", disable=not progress)
    for k, s0 in enumerate(range(0, n_scenes, per)):
        path = work / kind / f"{split}_{k:04d}.npz"
        paths.append(path)
        n = min(per, n_scenes - s0)
        if path.is_file() and chunk_version(path) == CHUNK_VERSIONS[kind]:
            bar.update(n)
            continue
        if maker is None:
            maker = (FrameRenderer(n_obs, env_kw) if kind == "camera"
                     else CabinetEnv(camera=False, n_obstacles=n_obs, **env_kw))
        xs, labs = [], []
        for i in range(s0, s0 + n):
            seed = train_seed(start + i)
            rng = np.random.default_rng([int(c.seed), seed])
            if kind == "camera":
                x, lab = maker.scene(seed, int(e.poses_per_scene), rng, recorded)
            else:
                x, lab = tactile_scene(maker, seed, int(e.pushes_per_scene), rng)
            if len(x):
                xs.append(x)
                labs.append({**lab, "seed": np.full(len(x), seed)})
            bar.update(1)
        _write_chunk(path, np.concatenate(xs), {k2: np.concatenate([d[k2] for d in labs]) for k2 in labs[0]},
                     CHUNK_VERSIONS[kind])
    bar.close()
    if maker is not None:
        maker.close()
    return paths


def _write_chunk(path: Path, x: np.ndarray, labels: dict, version: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, x=x, version=np.int64(version),
                            **{f"label_{k}": v for k, v in labels.items()})


def _subset(x: np.ndarray, labels: dict, keep: np.ndarray) -> tuple[np.ndarray, dict]:
    return x[keep], {k: v[keep] for k, v in labels.items()}


def load_chunks(paths: list[Path]) -> tuple[np.ndarray, dict]:
    """Concatenate chunk files: (inputs, labels key -> array)."""
    xs, labs = [], []
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            xs.append(z["x"])
            labs.append({k[6:]: z[k] for k in z.files if k.startswith("label_")})
    return np.concatenate(xs), {k: np.concatenate([d[k] for d in labs]) for k in labs[0]}


def pretrain_encoder(kind: str, c: DictConfig, progress: bool = True) -> dict:
    """Data, training, held-out errors and the weights file of one encoder; its JSON info."""
    from forcediff.model.pretrained import save_encoder
    from forcediff.pretrain import training as T

    e, work, t0 = c[kind], Path(c.work_dir), time.perf_counter()
    train_paths = _chunk_scenes(kind, "train", c, work, int(c.seed_offset), int(e.scenes), progress)
    held_paths = _chunk_scenes(kind, "heldout", c, work, int(c.heldout_offset), int(e.heldout_scenes),
                               progress)
    t_data = time.perf_counter() - t0
    x_raw, labels = load_chunks(train_paths)
    hx_raw, hlabels = load_chunks(held_paths)
    if kind == "tactile":   # drop the few samples of objects wedged at placement (tactile_episodes)
        from forcediff.pretrain.tactile_episodes import plausible

        x_raw, labels = _subset(x_raw, labels, plausible(labels))
        hx_raw, hlabels = _subset(hx_raw, hlabels, plausible(hlabels))
    geometry = ({"camera_resize": list(e.camera_resize) if e.camera_resize else None,
                 "crop_size": list(e.crop_size)} if kind == "camera"
                else {"tactile_upsample": list(e.tactile_upsample) if e.tactile_upsample else None})
    if kind == "camera":
        def prep(a):
            return (T.camera_inputs(a, e.camera_resize))
        targets, errors = T.camera_targets(labels), T.camera_errors
        model = T.EncoderWithHead("camera", crop_size=e.crop_size, random_crop=bool(e.random_crop))
    else:
        prep, targets, errors = T.tactile_inputs, T.tactile_targets(labels), T.tactile_errors
        model = T.EncoderWithHead("tactile", tactile_upsample=e.tactile_upsample)
    x, hx = prep(x_raw), prep(hx_raw)
    del x_raw, hx_raw
    stats = T.label_stats(targets, kind)
    t1 = time.perf_counter()
    T.train_encoder(model, x, targets, stats, int(e.steps), int(e.batch_size), float(e.lr),
                    work / f"{kind}_train.pt", int(c.save_every), int(c.seed), progress)
    t_train = time.perf_counter() - t1
    held = errors(T.predictions(model, hx, stats), hlabels)
    if kind == "tactile":   # what a plain rule on the same input reaches (tactile_episodes)
        from forcediff.pretrain.tactile_episodes import image_side_rule

        rule = T.side_scores(image_side_rule(hx.numpy()), hlabels["side"])
        held.update({f"side_{k}_image_rule": v for k, v in rule.items()})
    train_err = errors(T.predictions(model, x[:len(hx)], stats), {k: v[:len(hx)] for k, v in labels.items()})
    info = {"input": geometry, "pool": "avg", "normalisation": "GroupNorm (channels // 16)",
            "data": {"scenes": int(e.scenes), "samples": int(len(x)), "heldout_scenes": int(e.heldout_scenes),
                     "heldout_samples": int(len(hx)),
                     "seed_indices": [int(c.seed_offset), int(c.heldout_offset)],
                     "n_obstacles": list(c.n_obstacles) if c.n_obstacles else None,
                     "per_scene": int(e.poses_per_scene if kind == "camera" else e.pushes_per_scene),
                     "poses_from": str(e.poses_from) if kind == "camera" and e.get("poses_from") else None},
            "training": {"steps": int(e.steps), "batch_size": int(e.batch_size), "lr": float(e.lr),
                         "seed": int(c.seed), "random_crop": bool(e.get("random_crop", False))},
            "labels_version": CHUNK_VERSIONS[kind],
            "heldout_errors": held, "train_errors_same_count": train_err,
            "wall_s": {"data_this_call": t_data, "training_this_call": t_train},
            "machine": {"cpu": platform.processor() or platform.machine(),
                        "threads": torch.get_num_threads()},
            "date": time.strftime("%Y-%m-%d", time.gmtime())}
    out = Path(c.out_dir) / f"{kind}.safetensors"
    info["digest"] = save_encoder(out, kind, model.encoder.trunk, info)
    return info


def run(c: DictConfig, progress: bool = True) -> dict[str, dict]:
    """Pre-train every encoder of ``c.encoders``; their JSON infos."""
    torch.set_num_threads(int(c.threads))
    unknown = [k for k in c.encoders if k not in ("camera", "tactile")]
    if unknown:
        raise ValueError(f"config key `encoders`: unknown encoder(s) {unknown}; known: camera, tactile")
    return {kind: pretrain_encoder(kind, c, progress) for kind in c.encoders}


def main() -> None:
    """The ``forcediff-pretrain`` console script (Hydra, ``conf/pretrain.yaml``)."""
    import hydra

    from forcediff.cli import CONF_DIR

    @hydra.main(config_path=str(CONF_DIR), config_name="pretrain", version_base=None)
    def _main(cfg: DictConfig) -> None:
        infos = run(cfg, bool(cfg.progress_bar))
        for kind, info in infos.items():
            print(f"{kind}: {Path(cfg.out_dir) / (kind + '.safetensors')} {info['digest']}")
            print(json.dumps(info["heldout_errors"], indent=2))

    _main()
