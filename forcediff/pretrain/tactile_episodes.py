"""Simulated contact episodes for the tactile encoder: pushes against obstacles.

Each push (:func:`push_episode`) puts the end-effector beside an obstacle of a training scene,
a side face toward it (left or right at random) with a small gap, at a random height, yaw and
place along the skin, and then commands the TCP sideways into the obstacle by a random depth
with a random slide along the end-effector (shear), over :data:`PUSH_STEPS` control steps,
then holds for :data:`HOLD_STEPS`. Every control step gives one sample: the measured (noisy)
taxel forces, as the policy sees them, and labels from the noise-free sensor means:

================  ==========  ========================================================
label             shape       meaning
================  ==========  ========================================================
``side``          ()  int     0 no contact, 1 left, 2 right, 3 both (a side is in contact
                              when its peak taxel normal force exceeds :data:`CONTACT_N`)
``peak``          (2,) N      peak taxel normal force per side, compression positive
``normal``        (2,) N      total normal force per side (left, right), compression positive
``shear``         (2, 2) N    total shear (x along the end-effector toward the wrist, y) per side
``location``      (2, 2)      force-weighted taxel (column, row) per side, 0..6 (column 0 at the
                              tip); NaN for a side without contact
================  ==========  ========================================================

Contact is defined on the peak taxel, above the measurement noise, so that it can be told from
the image the encoder sees: each taxel axis carries Gaussian noise of σ = 0.15 N
(:class:`forcediff.sim.env.NoiseConfig`), so a side's *summed* normal force has σ ≈ 1.05 N, and
most grazing pushes spread well under 1 N over many taxels (median peak taxel 0.13 N): a
threshold on the total at a fraction of a newton labels contacts no image shows.
:func:`image_side_rule` is the plain detector on the encoder's input that the label must agree
with (tests/test_pretrain.py, and the reference beside the encoder's accuracy in the JSON).
"""

from __future__ import annotations

import math

import numpy as np

from forcediff.pretrain.camera_frames import check_training_seed, clear_overlaps, scene_geoms
from forcediff.schema import AXIS_X, AXIS_Y, AXIS_Z, N_TACTILE_SENSORS, TAXEL_COLS, yaw_to_quat
from forcediff.sim.env import WORKSPACE_HIGH, WORKSPACE_LOW, CabinetEnv, NoiseConfig
from forcediff.sim.mjcf import EE_THICKNESS
from forcediff.sim.objects import OBJECT_KINDS
from forcediff.tactile import BLOCK_ROWS, NORMAL_RANGE_N

TAXEL_NOISE_N = NoiseConfig().tactile
"""N: the simulator's measurement noise (σ) per taxel axis."""
CONTACT_N = 4.0 * TAXEL_NOISE_N
"""N: a side is in contact when its noise-free peak taxel normal force exceeds this (0.6 N)."""
RULE_N = CONTACT_N + TAXEL_NOISE_N
"""N: :func:`image_side_rule`'s threshold on the measured peak (the maximum of 49 noisy taxels
is biased up by about the noise σ)."""
LABELS_VERSION = 2
"""Version of the chunk labels (1: side from the total normal force > 0.3 N, no ``peak``)."""
PUSH_STEPS = 6
HOLD_STEPS = 2
PUSH_DEPTH = (0.0, 0.035)
"""m: how far past first touch the push is commanded (0: a graze or a miss)."""
SLIDE = 0.015
"""m: the push's slide along the end-effector is uniform in +-SLIDE."""
MAX_LABEL_N = 50.0
"""N: samples whose total normal or shear force on a side exceeds this are dropped from training
and evaluation (an object wedged against its neighbours when the end-effector was placed: about
0.2 % of the samples, with forces up to tens of kN that would dominate the label statistics)."""


def plausible(labels: dict) -> "np.ndarray":
    """(S,) bool: the samples whose per-side normal and shear forces are within :data:`MAX_LABEL_N`."""
    n = np.abs(labels["normal"]).reshape(len(labels["side"]), -1).max(1)
    sh = np.abs(labels["shear"]).reshape(len(labels["side"]), -1).max(1)
    return (n <= MAX_LABEL_N) & (sh <= MAX_LABEL_N)


def side_labels(tactile_true: np.ndarray) -> dict:
    """Labels of one observation from the noise-free taxel forces (2, 49, 3) N (see the module)."""
    f = np.asarray(tactile_true, np.float64)
    normal = -f[..., AXIS_Z].sum(-1)                                   # (2,)
    peak = np.clip((-f[..., AXIS_Z]).max(-1), 0.0, None)                # (2,)
    shear = np.stack([f[..., AXIS_X].sum(-1), f[..., AXIS_Y].sum(-1)], -1)  # (2, 2)
    touch = peak > CONTACT_N
    side = int(touch[0]) + 2 * int(touch[1])
    loc = np.full((N_TACTILE_SENSORS, 2), np.nan)
    idx = np.arange(f.shape[1])
    for s in range(N_TACTILE_SENSORS):
        w = np.clip(-f[s, :, AXIS_Z], 0.0, None)
        if touch[s] and w.sum() > 0:
            loc[s] = [(w * (idx % TAXEL_COLS)).sum() / w.sum(), (w * (idx // TAXEL_COLS)).sum() / w.sum()]
    return {"side": side, "peak": peak, "normal": normal, "shear": shear, "location": loc}


def image_side_rule(image: np.ndarray) -> np.ndarray:
    """(N,) contact side 0..3 read off the encoder's input by a plain rule: a side is in contact
    when its block's largest normal-force pixel exceeds :data:`RULE_N`.

    ``image``: (N, 3, 20, 5) in [-1, 1] (:func:`forcediff.pretrain.training.tactile_inputs`),
    channel 0 the normal force (0 .. 5 N of compression -> -1 .. 1), rows 0-9 left, 10-19 right."""
    x = np.asarray(image, np.float64)
    scale = abs(NORMAL_RANGE_N[1] - NORMAL_RANGE_N[0])
    normal = (x[:, 0] + 1.0) / 2.0 * scale                             # (N, 20, 5) N
    peak = np.stack([normal[:, :BLOCK_ROWS].max((1, 2)), normal[:, BLOCK_ROWS:].max((1, 2))], -1)
    touch = peak > RULE_N
    return touch[:, 0].astype(np.int64) + 2 * touch[:, 1].astype(np.int64)


def _pose_beside(rng, xy, radius, side: int) -> np.ndarray:
    """A TCP pose (x, y, z, yaw) with the object at ``xy`` just beside its ``side`` face
    (+1 left, -1 right), somewhere along the skin's 6 cm."""
    yaw = rng.uniform(-math.pi / 4, math.pi / 4)
    along = rng.uniform(0.0, 0.065)                  # object centre behind the tip, m
    gap = EE_THICKNESS / 2 + radius + rng.uniform(0.002, 0.008)
    c, s = math.cos(yaw), math.sin(yaw)
    rel = np.array([-along, side * gap])             # object in the TCP frame
    tcp = np.asarray(xy) - np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    return np.array([tcp[0], tcp[1], rng.uniform(0.04, 0.09), yaw])


def _penetrating(env: CabinetEnv) -> bool:
    """Whether any end-effector geom penetrates anything at the current pose."""
    d = env.data
    ee = env.model.geom_bodyid == env.ee_body
    return any(c.dist < -1e-4 and (ee[c.geom1] or ee[c.geom2]) for c in d.contact[:d.ncon])


def push_episode(env: CabinetEnv, rng: np.random.Generator, clear) -> tuple[list, list]:
    """One push in the env's current scene: (measured taxel forces per step, label dicts).
    ``clear()`` takes out the objects the end-effector overlaps (see :class:`TactileEpisodes`)."""
    d = env.data
    obst = rng.integers(1, len(env.obj_body))
    xy = d.xpos[env.obj_body[obst], :2].copy()
    side = 1 if rng.random() < 0.5 else -1
    kind = OBJECT_KINDS[env.obj_kinds[obst]]
    pose = _pose_beside(rng, xy, kind.radius * (math.sqrt(2.0) if kind.shape == "box" else 1.0), side)
    if np.any(pose < WORKSPACE_LOW) or np.any(pose > WORKSPACE_HIGH):
        return [], []
    d.qpos[env.ee_qadr] = pose
    d.qvel[:] = 0.0
    env._setpoint, env._target = pose.copy(), pose.copy()
    clear(keep=int(obst))
    if _penetrating(env):                            # into a wall or the floor: no push here
        return [], []
    c, s = math.cos(pose[3]), math.sin(pose[3])
    depth, slide = rng.uniform(*PUSH_DEPTH), rng.uniform(-SLIDE, SLIDE)
    push = np.array([c * slide - s * side * (0.008 + depth), s * slide + c * side * (0.008 + depth)])
    quat = yaw_to_quat(pose[3])
    forces, labels = [], []
    for k in range(PUSH_STEPS + HOLD_STEPS):
        frac = min(1.0, (k + 1) / PUSH_STEPS)
        action = np.array([*(pose[:2] + frac * push), pose[2], *quat, 0.0])
        env._target, env._command = env._parse_action(action)
        env._run_period(record=False)        # physics and sensors only: no episode clock or judge
        obs, true = env._observe()
        forces.append(obs["tactile"].copy())
        labels.append(side_labels(true["tactile"]))
    return forces, labels


def tactile_scene(env: CabinetEnv, seed: int, pushes: int, rng: np.random.Generator
                  ) -> tuple[np.ndarray, dict]:
    """(measured taxel forces (S, 2, 49, 3) float32 N, labels key -> (S, ...)) of ``pushes``
    pushes in training scene ``seed``, each from the settled scene (restored between pushes);
    a push whose start pose is blocked is drawn again (at most 4 x ``pushes`` draws)."""
    env.reset(seed=check_training_seed(seed))
    ee, geom_obj = scene_geoms(env)
    qpos0 = env.data.qpos.copy()
    forces, labels = [], []
    done = 0
    for _ in range(4 * int(pushes)):                 # a push that finds no room is tried elsewhere
        if done == int(pushes):
            break
        env.data.qpos[:] = qpos0
        env.suction.reset(env.data)
        f, lab = push_episode(env, rng, lambda keep: clear_overlaps(env, ee, geom_obj, keep))
        forces += f
        labels += lab
        done += bool(f)
    if not labels:
        return np.zeros((0, N_TACTILE_SENSORS, 49, 3), np.float32), {}
    return np.stack(forces).astype(np.float32), {k: np.array([x[k] for x in labels]) for k in labels[0]}
