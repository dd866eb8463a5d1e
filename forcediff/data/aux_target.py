"""Privileged target-localisation labels for the auxiliary training loss (``policy.aux_target``).

For every step of a *simulated* demonstration the label is the target object's horizontal
position relative to the TCP, in the TCP's horizontal frame::

    label = R(-yaw_tcp) @ (target_xy - tcp_xy)        (2,) m; x ahead of the TCP, y to its left

``target_xy`` is the target's pose after the scene has settled at reset (the simulator's
``info["privileged"]["target_pose"]``), ``tcp_xy`` and ``yaw_tcp`` come from the recorded
``tcp_pose``. The target stays where it was only until the robot first acts on it, so a step is
*valid* only before the episode's first suction-on command (``action`` gripper > 0.5): from
that step on the target may be held or moved and the label is masked out. (Contacts before the
first suction command may nudge the target by a few millimetres; the expert approaches it
without pushing it, so the rule keeps the approach and drops the retraction.)

The label is privileged simulator information, used at training time only (the policy's
auxiliary head is not used at inference). Real-robot datasets have none:
:func:`load_or_compute_labels` refuses them.

Resetting one environment per episode costs ~0.15 s, so the targets' initial poses are cached
once per buffer in a sidecar file beside it, ``<buffer>.aux_target.npz`` (:func:`cache_path`),
keyed by the episodes' scene seeds and by the environment spec that built the scenes; the
per-step labels are recomputed from the buffer (cheap) every run.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from forcediff.atomic import atomic_path
from forcediff.schema import ACTION_GRIPPER, ACTION_KEY, quat_to_yaw

AUX_TARGET_KEY = "aux_target"
"""Per-step label key, (n_steps, 2) float32 m, in the dataset's batches (B, n_obs_steps, 2)."""
AUX_VALID_KEY = "aux_target_valid"
"""Per-step validity key, (n_steps,) bool, in the dataset's batches (B, n_obs_steps)."""
CACHE_SUFFIX = ".aux_target.npz"
CACHE_VERSION = 1


class AuxTargetError(ValueError):
    """The dataset cannot provide target labels (real-robot episodes, no scene seed)."""


def relative_target(target_xy, tcp_xy, tcp_yaw) -> np.ndarray:
    """Target relative to the TCP in the TCP's horizontal frame.

    Args:
        target_xy: (..., 2) m, cabinet frame.
        tcp_xy: (..., 2) m, cabinet frame.
        tcp_yaw: (...) rad, the TCP's yaw about the vertical axis.
    Returns:
        (..., 2) float64 m: ``(target_xy - tcp_xy)`` rotated by ``-tcp_yaw``.
    """
    d = np.asarray(target_xy, np.float64) - np.asarray(tcp_xy, np.float64)
    yaw = np.asarray(tcp_yaw, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def valid_steps(action) -> np.ndarray:
    """(L,) bool: the steps of one episode before its first suction-on command
    (``action[:, ACTION_GRIPPER] > 0.5``); all true when suction is never commanded."""
    on = np.flatnonzero(np.asarray(action)[:, ACTION_GRIPPER] > 0.5)
    valid = np.ones(len(action), dtype=bool)
    if on.size:
        valid[on[0]:] = False
    return valid


def episode_labels(tcp_pose, action, target_xy) -> tuple[np.ndarray, np.ndarray]:
    """One episode's labels: ((L, 2) float32 m, (L,) bool valid) from its ``tcp_pose`` (L, 7)
    (xyz + quaternion xyzw), ``action`` (L, 8) and the target's initial ``target_xy`` (2,)."""
    tcp_pose = np.asarray(tcp_pose, np.float64)
    label = relative_target(np.asarray(target_xy)[None], tcp_pose[:, :2], quat_to_yaw(tcp_pose[:, 3:7]))
    return label.astype(np.float32), valid_steps(action)


def cache_path(buffer_path) -> Path:
    """The sidecar cache beside a buffer: ``<buffer_path>.aux_target.npz``."""
    p = Path(buffer_path)
    return p.with_name(p.name + CACHE_SUFFIX)


def env_key(env_spec: Mapping[str, Any] | None) -> str:
    """A digest of the environment spec that built the scenes (the cache is valid only for it)."""
    blob = json.dumps(dict(env_spec or {}), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _episode_seeds(buffer) -> np.ndarray:
    seeds = []
    for i in range(buffer.n_episodes):
        meta = buffer.episode_meta(i)
        if meta.get("source", "sim") != "sim":
            raise AuxTargetError(
                f"policy.aux_target needs simulated demonstrations: episode {i} of {buffer.path} is "
                f"recorded on the robot (source={meta.get('source')!r}) and has no privileged target "
                "pose; set policy.aux_target.enabled=false for real-robot datasets")
        if meta.get("seed") is None:
            raise AuxTargetError(f"policy.aux_target: episode {i} of {buffer.path} has no scene seed, "
                                 "so its target pose cannot be recovered")
        seeds.append(int(meta["seed"]))
    return np.asarray(seeds, dtype=np.int64)


def scene_targets(seeds, env_spec: Mapping[str, Any] | None) -> np.ndarray:
    """(n, 7) target poses (xyz m + quaternion xyzw) after reset of each scene seed, from the
    environment ``env_spec`` builds (Hydra-style ``_target_`` spec; default the task's default
    env), the simulator's with its camera off (the target's pose does not depend on it)."""
    from hydra.utils import instantiate

    from forcediff.task import DEFAULT_ENV

    spec = dict(env_spec or DEFAULT_ENV)
    if spec.get("_target_") == DEFAULT_ENV["_target_"]:
        spec["camera"] = False
    env = instantiate(spec)
    try:
        return np.stack([np.asarray(env.reset(seed=int(s))[1]["privileged"]["target_pose"], np.float64)
                         for s in seeds]) if len(seeds) else np.zeros((0, 7))
    finally:
        env.close()


def _read_cache(path: Path, key: str) -> dict[int, np.ndarray]:
    if not path.exists():
        return {}
    try:
        with np.load(path) as z:
            if int(z["version"]) != CACHE_VERSION or str(z["env_key"]) != key:
                return {}
            return {int(s): p for s, p in zip(z["seeds"], z["target_pose"])}
    except (OSError, KeyError, ValueError):   # a damaged cache is recomputed, never trusted
        return {}


def _write_cache(path: Path, key: str, poses: Mapping[int, np.ndarray]) -> None:
    seeds = np.array(sorted(poses), dtype=np.int64)
    stacked = np.stack([poses[int(s)] for s in seeds]) if len(seeds) else np.zeros((0, 7))
    with atomic_path(path) as tmp, open(tmp, "wb") as f:   # a reader sees old or new
        np.savez(f, version=CACHE_VERSION, env_key=key, seeds=seeds, target_pose=stacked)


def target_poses(buffer, env_spec: Mapping[str, Any] | None, cache: bool = True) -> np.ndarray:
    """(n_episodes, 7) initial target pose of every episode of ``buffer``, from the sidecar
    cache when it holds the episode's seed for this ``env_spec``, else by resetting the
    environment (then the cache is updated atomically). Raises :class:`AuxTargetError` for a
    real-robot episode or one without a seed."""
    seeds = _episode_seeds(buffer)
    key = env_key(env_spec)
    path = cache_path(buffer.path)
    known = _read_cache(path, key) if cache else {}
    missing = [int(s) for s in dict.fromkeys(seeds.tolist()) if int(s) not in known]
    if missing:
        known.update(zip(missing, scene_targets(missing, env_spec)))
        if cache:
            _write_cache(path, key, known)
    return np.stack([known[int(s)] for s in seeds]) if len(seeds) else np.zeros((0, 7))


def load_or_compute_labels(buffer, env_spec: Mapping[str, Any] | None,
                           cache: bool = True) -> dict[str, np.ndarray]:
    """Per-step labels of the whole buffer, aligned with its steps:
    ``{AUX_TARGET_KEY: (n_steps, 2) float32 m, AUX_VALID_KEY: (n_steps,) bool}``."""
    poses = target_poses(buffer, env_spec, cache)
    labels, valid = [], []
    for i in range(buffer.n_episodes):
        ep = buffer.get_episode(i, keys=("tcp_pose", ACTION_KEY))
        lab, ok = episode_labels(ep["tcp_pose"], ep[ACTION_KEY], poses[i, :2])
        labels.append(lab)
        valid.append(ok)
    if not labels:
        return {AUX_TARGET_KEY: np.zeros((0, 2), np.float32), AUX_VALID_KEY: np.zeros(0, bool)}
    return {AUX_TARGET_KEY: np.concatenate(labels), AUX_VALID_KEY: np.concatenate(valid)}
