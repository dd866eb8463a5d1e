"""The reference cases: fixed inputs, fixed seeds and the forcediff calls whose outputs are frozen.

Shared by the regenerator (``python -m tests.reference.regenerate``, which writes the outputs
into this folder) and ``tests/test_reference_outputs.py`` (which recomputes them and compares).
The inputs are drawn once by :func:`make_inputs` and then read from ``inputs.safetensors``, so
a change of numpy's random streams cannot move them; everything else is computed from them.

=====================  ==========================================================================
output file            what it freezes
=====================  ==========================================================================
``policy``             ``predict_action`` (B = 2, DDIM 10 steps) of the four ablations and of the
                       modality-dropout policy under each of the four evaluation masks; seeded
                       weights (``torch.manual_seed(WEIGHT_SEED)``, then the constructor) and
                       seeded sampling noise (``torch.Generator().manual_seed(NOISE_SEED)``);
                       the normaliser is the frozen one of ``normalizer``; also the first noise
                       the generator draws (the weights' sums are in ``manifest.json``)
``tactile``            the tactile image of fixed taxel forces (edge values included)
``schedulers``         beta schedules, ``add_noise``, DDIM trajectories (10 steps: three
                       prediction types with eta = 0, one with eta = 1) and DDPM trajectories (100
                       and 10 steps) of a fixed synthetic denoiser
``normalizer``         the state of ``Normalizer().fit`` on a fixed small replay buffer
=====================  ==========================================================================
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform as _platform
from pathlib import Path

import numpy as np
import torch

from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION, DROPOUT_MODALITIES
from forcediff.schema import ACTION_DIM, ACTION_KEY, HORIZON, N_OBS_STEPS, N_TAXELS

REFERENCE_DIR = Path(__file__).resolve().parent
INPUTS_FILE = "inputs.safetensors"
OUTPUT_FILES: dict[str, str] = {"policy": "policy.safetensors", "tactile": "tactile.safetensors",
                                "schedulers": "schedulers.safetensors",
                                "normalizer": "normalizer.safetensors"}
MANIFEST_FILE = "manifest.json"
"""What made each output file (:func:`platform`, threads), the reference policies' configs and
their weights' sums (:func:`weight_sums`)."""

INPUT_SEED = 38
"""numpy PCG64 seed of :func:`make_inputs` (only used when the inputs are drawn anew)."""
WEIGHT_SEED = 0
"""``torch.manual_seed`` before each reference policy is built."""
NOISE_SEED = 1
"""Seed of the ``torch.Generator`` handed to ``predict_action`` (and to the noisy schedulers)."""
BATCH = 2
"""Observation histories per ``predict_action`` call."""
POLICY_CONFIG: dict = {"down_dims": [32, 64, 128], "crop_size": [116, 116]}
"""The reference policies' constructor arguments besides ``modalities`` (the ``small`` preset,
spelled out so that a change of the preset does not move the references): every other argument
is the constructor's default, full ResNet-18 encoders included."""
POLICY_CASES: tuple[str, ...] = (*ABLATIONS, DROPOUT_ABLATION)
"""The four ablations and the modality-dropout policy."""
DROPOUT_EVAL_MASKS: dict[str, dict[str, bool]] = dict(ABLATIONS)
"""The evaluation masks the dropout policy is frozen under (one per ablation)."""
BUFFER_EPISODE_LENGTHS: tuple[int, ...] = (5, 7, 4)
"""Steps of each episode of the normaliser's fixed replay buffer."""
NORMALIZER_KEYS: tuple[str, ...] = ("tcp_pose", "wrench", ACTION_KEY)
"""The keys the fixed buffer holds: the normaliser's fitted keys, spelled out (a normaliser that
fits another key no longer fits this buffer, and the test says so)."""
SCHEDULER_TRAIN_STEPS = 100
"""num_train_timesteps of the scheduler cases (fixed here; the policy's default too)."""
DDIM_STEPS = 10
"""DDIM sampler steps of the scheduler cases (fixed here; the policy's default too)."""


# ----------------------------------------------------------------------------- inputs
def _unit_quats(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """``n`` unit quaternions x, y, z, w (float64) of rotations of at most ~``spread`` rad."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(-spread, spread, size=(n, 1))
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=1)


def _float32_unit(q: np.ndarray) -> np.ndarray:
    """float64 quaternions -> float32, renormalised in float64 first (norm within 1e-7 of 1)."""
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


def _camera(rng: np.random.Generator) -> np.ndarray:
    """(BATCH, N_OBS_STEPS, 128, 128, 3) uint8: a shelf-like gradient, a red block that moves
    between the two steps, and noise."""
    yy, xx = np.mgrid[0:128, 0:128]
    out = np.empty((BATCH, N_OBS_STEPS, 128, 128, 3), np.uint8)
    for b in range(BATCH):
        for t in range(N_OBS_STEPS):
            img = np.stack([xx * 1.5, yy * 1.2 + 30 * b, np.full_like(xx, 90 + 40 * t)], -1)
            img = img.astype(np.float64)
            top, left = 30 + 20 * b + 4 * t, 40 + 6 * t
            img[top:top + 30, left:left + 24] = (220, 30, 30)
            img += rng.normal(0, 12, size=img.shape)
            out[b, t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def _taxel_forces(rng: np.random.Generator) -> np.ndarray:
    """(6, 2, 49, 3) float32 taxel forces, N: four random frames (inside and beyond the image's
    ranges) and two of edge values (0, the range ends, just past them, byte boundaries)."""
    frames = np.empty((6, 2, N_TAXELS, 3), np.float64)
    frames[:4, ..., :2] = rng.uniform(-1.4, 1.4, size=(4, 2, N_TAXELS, 2))
    frames[:4, ..., 2] = rng.uniform(-6.0, 0.6, size=(4, 2, N_TAXELS))
    edges = np.array([0.0, -0.0, 1.0, -1.0, 1.0001, -1.0001, 0.5, -0.5, 1 / 255, -1 / 255,
                      2 / 255 - 1, 1 - 2 / 255, 5.0, -5.0, -5.0001, -5 / 255, -10 / 255, 0.02, 30.0, -30.0])
    flat = np.resize(edges, 2 * 2 * N_TAXELS * 3)
    frames[4:] = flat.reshape(2, 2, N_TAXELS, 3)
    frames[5, ..., 2] = -np.resize(edges, 2 * N_TAXELS).reshape(2, N_TAXELS) * 5   # normal edges
    return frames.astype(np.float32)


def _buffer(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The normaliser's fixed buffer, concatenated: ``tcp_pose``, ``wrench``, ``action`` (N, D)
    float32 and ``episode_ends`` (E,) int64. The commanded height is the same in every step (a
    constant component, as the expert's is), the measured height varies by less than the
    normaliser's ``range_eps`` (constant too) and the torque about z by just more (2e-4: fitted),
    some action quaternions lie in the far hemisphere (w < 0: the normaliser canonicalises them)
    and the gripper is 0 or 1."""
    n = int(sum(BUFFER_EPISODE_LENGTHS))
    pos = np.cumsum(rng.normal(0, 0.01, size=(n, 3)), axis=0) + [0.45, -0.02, 0.31]
    tcp = np.concatenate([pos, _unit_quats(rng, n, 0.3)], axis=1)
    tcp[:, 2] = 0.31 + np.linspace(0.0, 5e-5, n)
    wrench = np.concatenate([rng.normal(0, 4.0, size=(n, 3)), rng.normal(0, 0.4, size=(n, 3))], axis=1)
    wrench[:, 5] = np.linspace(-1e-4, 1e-4, n)
    aq = _unit_quats(rng, n, 0.3)
    aq[::3] *= -1.0
    act_pos = pos + rng.normal(0, 0.005, size=(n, 3))
    act_pos[:, 2] = 0.31
    grip = (np.arange(n) % 4 >= 2).astype(np.float64)[:, None]
    return {"tcp_pose": np.concatenate([tcp[:, :3], _float32_unit(tcp[:, 3:])], 1).astype(np.float32),
            "wrench": wrench.astype(np.float32),
            ACTION_KEY: np.concatenate([act_pos, _float32_unit(aq), grip], 1).astype(np.float32),
            "episode_ends": np.cumsum(BUFFER_EPISODE_LENGTHS).astype(np.int64)}


def make_inputs(seed: int = INPUT_SEED) -> dict[str, np.ndarray]:
    """Draw the fixed inputs (names as stored in ``inputs.safetensors``): ``obs/<key>`` raw
    schema observations (BATCH, N_OBS_STEPS, ...) — physically possible values, unit
    quaternions, one row grasping (pressure below -6.9 kPa) and one not, the height and the
    torque about z within the buffer's narrow ranges of them — ``buffer/<key>``
    (:func:`_buffer`), ``taxel_forces`` (6, 2, 49, 3) and the scheduler cases' ``scheduler/x_T``
    and ``scheduler/bias`` (BATCH, HORIZON, ACTION_DIM) float32."""
    rng = np.random.default_rng(seed)
    shape = (BATCH, N_OBS_STEPS)
    pos = rng.uniform([0.35, -0.1, 0.28], [0.55, 0.1, 0.34], size=shape + (3,))
    quat = _unit_quats(rng, BATCH * N_OBS_STEPS, 0.3).reshape(shape + (4,))
    tactile = np.concatenate([rng.uniform(-1.2, 1.2, size=shape + (2, N_TAXELS, 2)),
                              rng.uniform(-5.5, 0.3, size=shape + (2, N_TAXELS, 1))], axis=-1)
    wrench = np.concatenate([rng.normal(0, 4.0, size=shape + (3,)),
                             rng.normal(0, 0.4, size=shape + (3,))], -1)
    pos[..., 2] = 0.31 + rng.uniform(0.0, 5e-5, size=shape)   # the buffer's ranges of these two
    wrench[..., 5] = rng.uniform(-1e-4, 1e-4, size=shape)
    out = {"obs/camera": _camera(rng),
           "obs/tactile": tactile.astype(np.float32),
           "obs/wrench": wrench.astype(np.float32),
           "obs/tcp_pose": np.concatenate([pos, _float32_unit(quat)], -1).astype(np.float32),
           "obs/pressure": np.array([[[-35.0], [-34.2]], [[0.4], [-1.1]]], np.float32)}
    out |= {f"buffer/{k}": v for k, v in _buffer(rng).items()}
    out["taxel_forces"] = _taxel_forces(rng)
    out["scheduler/x_T"] = rng.normal(size=(BATCH, HORIZON, ACTION_DIM)).astype(np.float32)
    out["scheduler/bias"] = rng.normal(size=(BATCH, HORIZON, ACTION_DIM)).astype(np.float32)
    return out


def observations(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The ``obs/<key>`` inputs as the schema-keyed batch ``predict_action`` takes."""
    return {k.split("/", 1)[1]: v for k, v in inputs.items() if k.startswith("obs/")}


def buffer_episodes(inputs: dict[str, torch.Tensor]) -> list[dict[str, np.ndarray]]:
    """The fixed buffer's episodes, key -> (T, D) float32 numpy arrays."""
    ends = inputs["buffer/episode_ends"].numpy()
    starts = np.r_[0, ends[:-1]]
    return [{k: inputs[f"buffer/{k}"].numpy()[s:e] for k in NORMALIZER_KEYS} for s, e in zip(starts, ends)]


# ----------------------------------------------------------------------------- outputs
def normalizer_outputs(inputs: dict[str, torch.Tensor], buffer_dir: Path) -> dict[str, torch.Tensor]:
    """The state of ``Normalizer().fit`` on the fixed buffer, written as a replay buffer at
    ``buffer_dir`` (a new folder): every registered buffer of the normaliser."""
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.replay_buffer import ReplayBuffer

    with ReplayBuffer.create(buffer_dir, keys=NORMALIZER_KEYS) as buf:
        for episode in buffer_episodes(inputs):
            buf.add_episode(episode)
    with ReplayBuffer.open(buffer_dir, "r") as buf:
        norm = Normalizer().fit(buf)
    return {k: v.clone() for k, v in norm.state_dict().items()}


def tactile_outputs(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``image``: :func:`forcediff.tactile.tactile_image` of the fixed taxel forces, uint8 (6, 20, 5, 3)."""
    from forcediff.tactile import tactile_image

    return {"image": torch.from_numpy(tactile_image(inputs["taxel_forces"].numpy()))}


def synthetic_denoiser(x: torch.Tensor, t: int, bias: torch.Tensor) -> torch.Tensor:
    """The scheduler cases' stand-in for a network: 0.5 x + (t / 100) bias (elementwise, so its
    float32 result is the same on every CPU)."""
    return 0.5 * x + (t / SCHEDULER_TRAIN_STEPS) * bias


def _trajectory(sched, steps: int, x: torch.Tensor, bias: torch.Tensor, **step_kw) -> dict[str, torch.Tensor]:
    """Run ``sched`` for ``steps`` steps from ``x``: ``timesteps`` (steps,) int64, ``prev`` and
    ``x0`` (steps, *x.shape)."""
    sched.set_timesteps(steps)
    prev, x0 = [], []
    for t in sched.timesteps.tolist():
        out = sched.step(synthetic_denoiser(x, t, bias), t, x, **step_kw)
        x = out.prev_sample
        prev.append(x)
        x0.append(out.pred_original_sample)
    return {"timesteps": sched.timesteps.clone(), "prev": torch.stack(prev), "x0": torch.stack(x0)}


def scheduler_outputs(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Beta schedules, ``add_noise`` and sampler trajectories of :func:`synthetic_denoiser`.

    Deterministic cases (the same float32 on every CPU: elementwise arithmetic only):
    ``<schedule>/betas``, ``<schedule>/alphas_cumprod`` for both beta schedules, ``add_noise``
    at t = 0, 37, 99, and ``ddim/<prediction_type>/{prev,x0}`` (10 steps, eta = 0). Cases that
    draw noise from ``torch.Generator().manual_seed(NOISE_SEED)``: ``ddim_eta1/...`` (eta = 1),
    ``ddpm100/...`` (100 steps) and ``ddpm10/...`` (10 steps), of the first batch row for DDPM.
    """
    from forcediff.model.schedulers import BETA_SCHEDULES, PREDICTION_TYPES, DDIMScheduler, DDPMScheduler

    x, bias = inputs["scheduler/x_T"], inputs["scheduler/bias"]
    out: dict[str, torch.Tensor] = {}
    for schedule in BETA_SCHEDULES:
        s = DDPMScheduler(SCHEDULER_TRAIN_STEPS, beta_schedule=schedule)
        out[f"{schedule}/betas"], out[f"{schedule}/alphas_cumprod"] = s.betas, s.alphas_cumprod
    ddpm = DDPMScheduler(SCHEDULER_TRAIN_STEPS)
    t = torch.tensor([0, 37], dtype=torch.long)
    out["add_noise"] = torch.cat([ddpm.add_noise(x, bias, t),
                                  ddpm.add_noise(x[:1], bias[:1], torch.tensor([99]))])
    for kind in PREDICTION_TYPES:
        sched = DDIMScheduler(SCHEDULER_TRAIN_STEPS, prediction_type=kind)
        out |= {f"ddim/{kind}/{k}": v for k, v in _trajectory(sched, DDIM_STEPS, x, bias).items()}
    gen = torch.Generator().manual_seed(NOISE_SEED)
    traj = _trajectory(DDIMScheduler(SCHEDULER_TRAIN_STEPS), DDIM_STEPS, x, bias, eta=1.0, generator=gen)
    out |= {f"ddim_eta1/{k}": v for k, v in traj.items()}
    for steps in (SCHEDULER_TRAIN_STEPS, DDIM_STEPS):
        gen = torch.Generator().manual_seed(NOISE_SEED)
        traj = _trajectory(DDPMScheduler(SCHEDULER_TRAIN_STEPS), steps, x[:1], bias[:1], generator=gen)
        out |= {f"ddpm{steps}/{k}": v for k, v in traj.items()}
    return out


def build_policy(case: str, normalizer_state: dict[str, torch.Tensor]):
    """The reference policy of ``case`` (an ablation name or ``dropout``), in eval mode:
    ``torch.manual_seed(WEIGHT_SEED)``, then ``DiffusionPolicy(modalities, **POLICY_CONFIG)``
    (``mask_input=True`` for dropout), then the frozen normaliser state."""
    from forcediff.model.policy import DiffusionPolicy

    if case == DROPOUT_ABLATION:
        modalities, extra = DROPOUT_MODALITIES, {"mask_input": True}
    else:
        modalities, extra = ABLATIONS[case], {}
    torch.manual_seed(WEIGHT_SEED)
    policy = DiffusionPolicy(modalities=dict(modalities), **POLICY_CONFIG, **extra)
    policy.normalizer.load_state_dict(normalizer_state)
    return policy.eval()


def policy_config(policy) -> dict:
    """The policy's stored constructor arguments as a plain dict (a dataclass config too)."""
    config = policy.config
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)


def policy_actions(policy, obs: dict[str, torch.Tensor],
                   eval_mask: dict[str, bool] | None = None) -> torch.Tensor:
    """``predict_action`` (BATCH, 8, 8) under ``eval_mask`` (None = as trained) with the
    sampling noise of ``NOISE_SEED``."""
    policy.set_eval_modalities(eval_mask)
    try:
        return policy.predict_action(obs, generator=torch.Generator().manual_seed(NOISE_SEED))
    finally:
        policy.set_eval_modalities(None)


def policy_output_names(case: str) -> list[tuple[str, dict[str, bool] | None]]:
    """(output name, evaluation mask) of every ``predict_action`` frozen for ``case``."""
    if case == DROPOUT_ABLATION:
        return [(f"action/{DROPOUT_ABLATION}:{m}", mask) for m, mask in DROPOUT_EVAL_MASKS.items()]
    return [(f"action/{case}", None)]


def run_policy_case(case: str, obs: dict[str, torch.Tensor], normalizer_state: dict[str, torch.Tensor]):
    """Build ``case``'s policy and run its frozen ``predict_action`` calls: (policy, output name ->
    actions). Call it inside :func:`one_thread`."""
    policy = build_policy(case, normalizer_state)
    return policy, {name: policy_actions(policy, obs, mask) for name, mask in policy_output_names(case)}


def weight_architecture(case: str) -> str:
    """The key under which ``case``'s weight sums are frozen: the four ablations share one
    architecture and seed, hence one set of weights (``ablations``); the dropout policy's
    U-Net takes the mask as extra condition features (``dropout``)."""
    return DROPOUT_ABLATION if case == DROPOUT_ABLATION else "ablations"


def initial_noise() -> torch.Tensor:
    """The first noise ``predict_action`` draws from its generator: (BATCH, HORIZON, 8)."""
    from forcediff.model.schedulers import randn

    return randn((BATCH, HORIZON, ACTION_DIM), torch.Generator().manual_seed(NOISE_SEED), "cpu")


def weight_sums(module: torch.nn.Module) -> dict[str, list[float]]:
    """Per state entry: [sum, sum of absolute values] in float64, the weights' fingerprint:
    bitwise the same on the platform of the references, and portable within a relative 1e-6 (a
    last-bit difference of a seeded draw moves it by ~1e-7 relative, another draw by far more)."""
    out = {}
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().to(torch.float64) if t.dtype == torch.bool else t.detach()
        out[name] = [float(t.sum(dtype=torch.float64)), float(t.abs().sum(dtype=torch.float64))]
    return out


@contextlib.contextmanager
def one_thread():
    """Run the block with one intra-op thread (the thread count changes how a convolution's
    work is split, hence its float32 rounding); the previous count is restored after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return _platform.processor() or _platform.machine()


KERNEL_ENV: tuple[str, ...] = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS",
                               "MKL_CBWR")
"""Environment variables that make oneDNN or MKL choose other kernels (part of :func:`platform`
when set)."""


def platform() -> dict[str, str]:
    """What decides the bits of the outputs that are not exact everywhere: torch's version, the
    CPU capability ATen dispatches to, the CPU model (libraries pick kernels by it) and any
    :data:`KERNEL_ENV` setting."""
    out = {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "cpu": cpu_model()}
    return out | {k: os.environ[k] for k in KERNEL_ENV if k in os.environ}
