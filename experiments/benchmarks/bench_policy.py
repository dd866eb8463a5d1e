"""Policy speed: forcediff's DiffusionPolicy against LeRobot's, same architecture, same run.

Both sides build Diffusion Policy with one 128x128 camera (ResNet-18, GroupNorm, spatial softmax
with 32 keypoints, 116x116 crop), a 14-d low-dimensional state, n_obs_steps 2, horizon 16, the
ConditionalUnet1D with down_dims [512, 1024, 2048] (263 M parameters); the script checks that
the parameter counts and the input sizes agree. Measurements are *interleaved* (LeRobot,
forcediff, LeRobot, ...) in one process, so a change of machine load hits both sides alike:

* training step (forward + backward + optimiser step) at batch 64: median seconds and samples/s
  (LeRobot fp32 as shipped, with its own optimiser preset — torch ``Adam``, lr 1e-4, betas
  (0.95, 0.999), weight decay 1e-6; forcediff with its recipe — ``make_optimizer``: AdamW, same
  hyper-parameters, fused kernel — with bf16 autocast + channels_last, and in fp32);
* chunk latency at batch 1 with DDIM 10 steps (LeRobot fp32; forcediff bf16 weights, int8
  weights and fp32);
* one denoising step (the U-Net alone, batch 1) against the weight-streaming floor
  (U-Net weight bytes / read bandwidth measured in the same run);
* forcediff's own full configuration (camera + tactile ResNet-18s, 512-d pooled features);
* with ``--compile``: the camera-only policy's chunk with ``compile_networks()`` (inductor)
  against the same weights eager, and the compile time.

``--no-lerobot`` (implied when LeRobot is not installed and ``--lerobot-python`` does not
exist) measures forcediff's side alone, so the bf16 / int8 / fp32 ratios still come from one run.

Wall-clock and process CPU seconds are both reported (on a shared machine the CPU-second ratio
is the steadier one). LeRobot comes from a separate venv (its torch pin must not replace the
installed torch): ``bash scripts/make_lerobot_venv.sh`` makes ``.venv-lerobot/`` with
``--system-site-packages``, so it sees the same torch and forcediff, and the script re-runs
itself with that venv's interpreter.

Usage::

    python experiments/benchmarks/bench_policy.py [--lerobot-python .venv-lerobot/bin/python]
        [--batch 64 --train-steps 3 --chunks 5 --threads 2 --no-fp32-train --compile]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import time

import torch
from _synthetic import CAMERA, HORIZON, N_OBS, forcediff_batch, raw_obs  # this folder's shared inputs

STATE_DIM, ACTION_DIM = 14, 8
CROP = (116, 116)
DOWN_DIMS = [512, 1024, 2048]
FD_DTYPES = ("bfloat16", "int8", "float32")
"""forcediff's inference dtypes, timed interleaved."""


class Timer:
    """Collects wall-clock and process CPU seconds of repeated calls under a name."""

    def __init__(self):
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def __call__(self, name: str, fn, record: bool = True):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        if record:
            self.wall.setdefault(name, []).append(time.perf_counter() - w0)
            self.cpu.setdefault(name, []).append(time.process_time() - c0)
        return out

    def med(self, name: str, cpu: bool = False) -> float:
        return statistics.median((self.cpu if cpu else self.wall)[name])


def read_bandwidth_gbs(n_bytes: int = 1 << 30) -> float:
    """Read bandwidth (GB/s) of a sum over an n_bytes fp32 tensor, median of 5."""
    a = torch.ones(n_bytes // 4)
    a.sum()
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        a.sum()
        ts.append(time.perf_counter() - t0)
    return n_bytes / statistics.median(ts) / 1e9


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def forcediff_optimizer(params):
    """forcediff's training recipe (``forcediff.workspace.optim.make_optimizer``, default config)."""
    from forcediff.workspace.config import TrainingConfig
    from forcediff.workspace.optim import make_optimizer

    return make_optimizer(params, TrainingConfig())


def lerobot_optimizer(policy):
    """LeRobot's own recipe for its diffusion policy (``get_optimizer_preset``: torch Adam)."""
    return policy.config.get_optimizer_preset().build(policy.parameters())


# ------------------------------------------------------------------------------ LeRobot side
def build_lerobot():
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.manual_seed(0)
    cfg = DiffusionConfig(
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, CAMERA, CAMERA)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        n_obs_steps=N_OBS, horizon=HORIZON, n_action_steps=8, crop_shape=CROP, down_dims=tuple(DOWN_DIMS),
        pretrained_backbone_weights=None, use_group_norm=True, spatial_softmax_num_keypoints=32,
        noise_scheduler_type="DDIM", num_inference_steps=10, device="cpu")
    return DiffusionPolicy(cfg)


def lerobot_batch(b: int) -> dict:
    """LeRobot's (already normalised) training batch."""
    return {"observation.image": torch.rand(b, N_OBS, 3, CAMERA, CAMERA),
            "observation.state": torch.randn(b, N_OBS, STATE_DIM),
            "action": torch.rand(b, HORIZON, ACTION_DIM) * 2 - 1,
            "action_is_pad": torch.zeros(b, HORIZON, dtype=torch.bool)}


def lerobot_sizes(policy, batch) -> dict:
    unet = policy.diffusion.unet
    cond = unet.down_modules[0][0].cond_encoder[1].in_features - unet.diffusion_step_encoder[-1].out_features
    return {"image": list(batch["observation.image"].shape), "state": list(batch["observation.state"].shape),
            "action": list(batch["action"].shape), "global_cond": cond}


# ------------------------------------------------------------------------------ forcediff side
def build_forcediff(full: bool):
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    mods = {"wrench": True, "tactile": True}
    if full:   # forcediff's own configuration: camera + tactile ResNet-18s with 512-d pooled features
        kw = dict(down_dims=DOWN_DIMS, crop_size=list(CROP))
    else:      # LeRobot's architecture: camera only, spatial softmax 32 keypoints, 14-d state
        kw = dict(down_dims=DOWN_DIMS, crop_size=list(CROP), camera_pool="spatial_softmax", num_keypoints=32,
                  use_tactile_encoder=False)
    policy = DiffusionPolicy(mods, **kw)
    policy.set_normalizer(Normalizer().fit(synthetic_episode(200, seed=0)))
    return policy


def forcediff_sizes(policy, b: int) -> dict:
    return {"image": [b, N_OBS, 3, CAMERA, CAMERA], "state": [b, N_OBS, STATE_DIM],
            "action": [b, HORIZON, ACTION_DIM], "global_cond": policy.obs_encoder.output_dim}


def forcediff_train_step(policy, opt, batch, bf16: bool):
    policy.train_bf16 = bf16
    loss = policy.compute_loss(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def forcediff_chunk(policy, obs, dtype: str):
    policy.set_inference_dtype(dtype)
    with torch.inference_mode():
        return policy.predict_action(obs, generator=torch.Generator().manual_seed(0))


def forcediff_unet_step(policy, dtype: str):
    policy.set_inference_dtype(dtype)
    with torch.inference_mode():
        cond = torch.zeros(1, policy.obs_encoder.output_dim)
        film = [f[0] for f in policy.unet.film_params(torch.tensor([50]), cond)]
        x = torch.zeros(1, HORIZON, ACTION_DIM)
        policy.unet(x, None, None, film=film)                  # builds the weight cache if needed
        t0 = time.perf_counter()
        for _ in range(5):
            policy.unet(x, None, None, film=film)
        return (time.perf_counter() - t0) / 5


# ------------------------------------------------------------------------------ run
def run(args) -> dict:
    tm = Timer()
    res: dict = {"batch": args.batch, "threads": torch.get_num_threads()}
    finite = compare(args, tm, res)     # returns, so both 263 M models are freed before the next one
    gc.collect()
    finite &= full_config(args, tm, res)
    if args.compile:
        gc.collect()
        finite &= compiled_config(args, tm, res)
    res["finite"] = finite
    res["read_bandwidth_gbs"] = read_bandwidth_gbs()
    res["wall"], res["cpu"] = tm.wall, tm.cpu
    return res


def compare(args, tm: Timer, res: dict) -> bool:
    """LeRobot vs forcediff on the same architecture, interleaved; returns whether all actions are finite."""
    b = args.batch
    lr_policy, fd_policy = (None if args.no_lerobot else build_lerobot()), build_forcediff(full=False)
    lr_b, fd_b = lerobot_batch(b), forcediff_batch(b)
    res["params"] = {"lerobot": n_params(lr_policy) if lr_policy else None, "forcediff": n_params(fd_policy),
                     "lerobot_unet": n_params(lr_policy.diffusion.unet) if lr_policy else None,
                     "forcediff_unet": n_params(fd_policy.unet)}
    res["inputs"] = {"lerobot": lerobot_sizes(lr_policy, lr_b) if lr_policy else None,
                     "forcediff": forcediff_sizes(fd_policy, b)}
    print("parameters", res["params"], "\ninputs", res["inputs"], flush=True)

    # ---- inference, interleaved
    if lr_policy is None:
        return forcediff_inference(args, tm, res, fd_policy)
    lr_policy.eval()
    fd_policy.eval()
    lr_obs = {"observation.state": torch.randn(1, N_OBS, STATE_DIM),
              "observation.images": torch.rand(1, N_OBS, 1, 3, CAMERA, CAMERA)}
    fd_obs = raw_obs(1, N_OBS)
    lr_unet = lr_policy.diffusion.unet
    gcond = torch.zeros(1, res["inputs"]["lerobot"]["global_cond"])

    def lr_chunk():
        with torch.inference_mode():
            return lr_policy.diffusion.generate_actions(lr_obs)

    def lr_step():
        with torch.inference_mode():
            x, t = torch.zeros(1, HORIZON, ACTION_DIM), torch.tensor([50])
            lr_unet(x, t, global_cond=gcond)
            t0 = time.perf_counter()
            for _ in range(5):
                lr_unet(x, t, global_cond=gcond)
            return (time.perf_counter() - t0) / 5

    finite = True
    for i in range(args.chunks + 1):
        rec = i > 0
        finite &= bool(torch.isfinite(tm("chunk_lerobot", lr_chunk, rec)).all())
        for dt in FD_DTYPES:
            out = tm(f"chunk_forcediff_{dt}", lambda dt=dt: forcediff_chunk(fd_policy, fd_obs, dt), rec)
            finite &= bool(torch.isfinite(out).all())
    res["step_s"] = {"lerobot": [lr_step() for _ in range(3)],
                     **{f"forcediff_{dt}": [forcediff_unet_step(fd_policy, dt) for _ in range(3)]
                        for dt in FD_DTYPES}}
    fd_policy.set_inference_dtype("float32")
    print("inference done", flush=True)
    if args.inference_only:
        return finite

    # ---- training, interleaved
    lr_policy.train()
    fd_policy.train()
    lr_opt, fd_opt = lerobot_optimizer(lr_policy), forcediff_optimizer(fd_policy.parameters())

    def lr_train():
        loss, _ = lr_policy.forward(lr_b)
        lr_opt.zero_grad(set_to_none=True)
        loss.backward()
        lr_opt.step()

    for i in range(args.train_steps + 1):
        rec = i > 0
        tm("train_lerobot", lr_train, rec)
        tm("train_forcediff_bf16", lambda: forcediff_train_step(fd_policy, fd_opt, fd_b, True), rec)
        if not args.no_fp32_train:
            tm("train_forcediff_fp32", lambda: forcediff_train_step(fd_policy, fd_opt, fd_b, False), rec)
        print(f"training round {i} done", flush=True)
    return finite


def forcediff_inference(args, tm: Timer, res: dict, fd_policy) -> bool:
    """forcediff's chunk and U-Net step in every inference dtype, interleaved (no LeRobot)."""
    fd_policy.eval()
    fd_obs, finite = raw_obs(1, N_OBS), True
    for i in range(args.chunks + 1):
        for dt in FD_DTYPES:
            out = tm(f"chunk_forcediff_{dt}", lambda dt=dt: forcediff_chunk(fd_policy, fd_obs, dt), i > 0)
            finite &= bool(torch.isfinite(out).all())
    res["step_s"] = {f"forcediff_{dt}": [] for dt in FD_DTYPES}
    for _ in range(3):
        for dt in FD_DTYPES:
            res["step_s"][f"forcediff_{dt}"].append(forcediff_unet_step(fd_policy, dt))
    fd_policy.set_inference_dtype("float32")
    print("inference done", flush=True)
    return finite


def full_config(args, tm: Timer, res: dict) -> bool:
    """forcediff's own configuration (camera + tactile ResNet-18s); returns whether actions are finite."""
    fd_b, fd_obs, finite = forcediff_batch(args.batch), raw_obs(1, N_OBS), True
    full = build_forcediff(full=True)
    res["full"] = {"params": n_params(full), "unet_params": n_params(full.unet),
                   "global_cond": full.obs_encoder.output_dim}
    if not args.inference_only:
        full_opt = forcediff_optimizer(full.parameters())
        for i in range(args.train_steps + 1):
            tm("train_full_bf16", lambda: forcediff_train_step(full, full_opt, fd_b, True), i > 0)
        full_opt.state.clear()
    full.eval()
    for i in range(args.chunks + 1):
        for dt in FD_DTYPES:
            out = tm(f"chunk_full_{dt}", lambda dt=dt: forcediff_chunk(full, fd_obs, dt), i > 0)
            finite &= bool(torch.isfinite(out).all())
    return finite


def compiled_config(args, tm: Timer, res: dict) -> bool:
    """The camera-only forcediff policy with ``compile_networks()`` against the same weights eager."""
    eager, fd_obs, finite = build_forcediff(full=False).eval(), raw_obs(1, N_OBS), True
    compiled = build_forcediff(full=False).eval()
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_networks()
    t0 = time.perf_counter()
    forcediff_chunk(compiled, fd_obs, "bfloat16")                  # compiles the batch-1 graphs
    res["compile_s"] = time.perf_counter() - t0
    for i in range(args.chunks + 1):
        tm("chunk_eager_bfloat16", lambda: forcediff_chunk(eager, fd_obs, "bfloat16"), i > 0)
        out = tm("chunk_compiled_bfloat16", lambda: forcediff_chunk(compiled, fd_obs, "bfloat16"), i > 0)
        finite &= bool(torch.isfinite(out).all())
    return finite


def report_forcediff(r: dict) -> str:
    """forcediff alone (``--no-lerobot``): chunk and U-Net step per inference dtype."""
    med = statistics.median
    w, c, s, bw = r["wall"], r["cpu"], r["step_s"], r["read_bandwidth_gbs"]
    n = r["params"]["forcediff_unet"]
    bytes_per = {"float32": 4, "bfloat16": 2, "int8": 1}
    rows = ["| forcediff, LeRobot's architecture (camera only) | " + " | ".join(FD_DTYPES)
            + " | fp32 / int8 |", "| --- |" + " --- |" * (len(FD_DTYPES) + 1)]
    for name, key, d, fmt in (("chunk latency, batch 1, DDIM 10, wall s", "chunk_forcediff", w, ".3f"),
                              ("chunk latency, CPU s", "chunk_forcediff", c, ".3f")):
        vals = {dt: med(d[f"{key}_{dt}"]) for dt in FD_DTYPES}
        rows.append(f"| {name} | " + " | ".join(f"{vals[dt]:{fmt}}" for dt in FD_DTYPES)
                    + f" | {vals['float32'] / vals['int8']:.2f}x |")
    steps = {dt: 1e3 * med(s[f"forcediff_{dt}"]) for dt in FD_DTYPES}
    rows.append("| one denoising step (U-Net alone, batch 1), wall ms | "
                + " | ".join(f"{steps[dt]:.1f}" for dt in FD_DTYPES)
                + f" | {steps['float32'] / steps['int8']:.2f}x |")
    rows.append(f"| weight-streaming floor per step, ms (U-Net bytes / {bw:.1f} GB/s read) | "
                + " | ".join(f"{1e3 * bytes_per[dt] * n / (bw * 1e9):.1f}" for dt in FD_DTYPES) + " | |")
    f = r["full"]
    rows += ["", f"| forcediff full configuration ({f['params']:,} parameters), chunk, batch 1, wall s | "
             + " | ".join(FD_DTYPES) + " |", "| --- |" + " --- |" * len(FD_DTYPES),
             "| DDIM 10 | " + " | ".join(f"{med(w[f'chunk_full_{dt}']):.3f}" for dt in FD_DTYPES) + " |"]
    return "\n".join(rows)


def report(r: dict) -> str:
    med = statistics.median
    w, c, b = r["wall"], r["cpu"], r["batch"]
    bw = r["read_bandwidth_gbs"]
    p = r["params"]
    floor32 = 4 * p["lerobot_unet"] / (bw * 1e9)
    floor16 = 2 * p["forcediff_unet"] / (bw * 1e9)
    fp32_train = "train_forcediff_fp32" in w

    def ratio(ref, key, d):
        return med(d[ref]) / med(d[key])

    nan = [float("nan")]
    trained = "train_lerobot" in w
    for d in (w, c):     # --inference-only: no training rows measured
        for k in ("train_lerobot", "train_forcediff_bf16", "train_full_bf16"):
            d.setdefault(k, nan)
    t_lr, t16 = med(w["train_lerobot"]), med(w["train_forcediff_bf16"])
    t32 = med(w["train_forcediff_fp32"]) if fp32_train else float("nan")
    c_lr, c16 = med(w["chunk_lerobot"]), med(w["chunk_forcediff_bfloat16"])
    c32 = med(w["chunk_forcediff_float32"])
    s = r["step_s"]
    rows = [
        "| measurement | LeRobot 0.4.4 (fp32) | forcediff bf16 | forcediff fp32 "
        "| ratio bf16 (fp32) vs LeRobot |",
        "| --- | --- | --- | --- | --- |",
        f"| parameters | {p['lerobot']:,} | {p['forcediff']:,} | {p['forcediff']:,} | equal: "
        f"{p['lerobot'] == p['forcediff']} |",
        f"| training step, batch {b}, wall s (median) | {t_lr:.2f} | {t16:.2f} | {t32:.2f} | "
        f"{t_lr / t16:.2f}x ({t_lr / t32:.2f}x) |",
        f"| training step, CPU s (median) | {med(c['train_lerobot']):.2f} | "
        f"{med(c['train_forcediff_bf16']):.2f} | "
        + (f"{med(c['train_forcediff_fp32']):.2f}" if fp32_train else "-")
        + f" | {ratio('train_lerobot', 'train_forcediff_bf16', c):.2f}x"
        + (f" ({ratio('train_lerobot', 'train_forcediff_fp32', c):.2f}x)" if fp32_train else "") + " |",
        f"| training samples/s (wall) | {b / t_lr:.1f} | {b / t16:.1f} | {b / t32:.1f} | |",
        f"| chunk latency, batch 1, DDIM 10, wall s | {c_lr:.3f} | {c16:.3f} | {c32:.3f} | "
        f"{c_lr / c16:.2f}x ({c_lr / c32:.2f}x) |",
        f"| chunk latency, CPU s | {med(c['chunk_lerobot']):.3f} | "
        f"{med(c['chunk_forcediff_bfloat16']):.3f} | {med(c['chunk_forcediff_float32']):.3f} | "
        f"{ratio('chunk_lerobot', 'chunk_forcediff_bfloat16', c):.2f}x "
        f"({ratio('chunk_lerobot', 'chunk_forcediff_float32', c):.2f}x) |",
        f"| one denoising step (U-Net alone, batch 1), ms | {1e3 * med(s['lerobot']):.1f} | "
        f"{1e3 * med(s['forcediff_bfloat16']):.1f} | {1e3 * med(s['forcediff_float32']):.1f} | |",
        f"| weight-streaming floor per step, ms (U-Net bytes / {bw:.1f} GB/s read) | {1e3 * floor32:.1f} | "
        f"{1e3 * floor16:.1f} | {1e3 * floor32:.1f} | |",
    ]
    f = r["full"]
    full_rows = [
        "| forcediff full configuration (camera + tactile ResNet-18, 512-d pooled) | value |",
        "| --- | --- |",
        f"| parameters | {f['params']:,} (U-Net {f['unet_params']:,}; global cond {f['global_cond']}) |",
        f"| training step, batch {b}, bf16 autocast, wall s | {med(w['train_full_bf16']):.2f} "
        f"({b / med(w['train_full_bf16']):.1f} samples/s) |",
        f"| chunk latency, batch 1, DDIM 10, bf16 / fp32, wall s | {med(w['chunk_full_bfloat16']):.3f} / "
        f"{med(w['chunk_full_float32']):.3f} |",
    ]
    if "compile_s" in r:
        full_rows += [
            "", "| camera-only forcediff, bf16, `compile_networks()` | eager | compiled |",
            "| --- | --- | --- |",
            f"| chunk latency, batch 1, DDIM 10, wall s | {med(w['chunk_eager_bfloat16']):.3f} | "
            f"{med(w['chunk_compiled_bfloat16']):.3f} (compile {r['compile_s']:.0f} s) |",
        ]
    if not trained:
        rows = [r for r in rows if "training" not in r]
        full_rows = [r for r in full_rows if "training" not in r]
    return "\n".join(rows) + "\n\n" + "\n".join(int8_rows(r)) + "\n\n" + "\n".join(full_rows)


def int8_rows(r: dict) -> list[str]:
    """forcediff's int8 weights (``inference_dtype=int8``) against LeRobot, same run."""
    med = statistics.median
    w, c, s = r["wall"], r["cpu"], r["step_s"]
    floor8 = r["params"]["forcediff_unet"] / (r["read_bandwidth_gbs"] * 1e9)
    rows = ["| inference, batch 1, DDIM 10 | LeRobot 0.4.4 (fp32) | forcediff int8 | ratio vs LeRobot |",
            "| --- | --- | --- | --- |"]
    for name, d in (("chunk latency, wall s", w), ("chunk latency, CPU s", c)):
        lr, i8 = med(d["chunk_lerobot"]), med(d["chunk_forcediff_int8"])
        rows.append(f"| {name} | {lr:.3f} | {i8:.3f} | **{lr / i8:.2f}x** |")
    lr, i8 = med(s["lerobot"]), med(s["forcediff_int8"])
    rows.append(f"| one denoising step (U-Net alone), ms | {1e3 * lr:.1f} | {1e3 * i8:.1f} "
                f"| {lr / i8:.2f}x |")
    rows.append(f"| int8 weight-streaming floor per step, ms | | {1e3 * floor8:.1f} | |")
    if "chunk_full_int8" in w:
        rows.append(f"| forcediff full configuration, chunk, wall s | | {med(w['chunk_full_int8']):.3f} | |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lerobot-python", default=".venv-lerobot/bin/python")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-fp32-train", action="store_true", help="skip forcediff's fp32 training steps")
    ap.add_argument("--inference-only", action="store_true", help="skip every training measurement")
    ap.add_argument("--no-lerobot", action="store_true",
                    help="forcediff only (inference dtypes; implies --inference-only)")
    ap.add_argument("--compile", action="store_true",
                    help="also time the camera-only policy's chunk with compile_networks() (inductor)")
    ap.add_argument("--json", default=None, help="also write the raw results here")
    ap.add_argument("--down-dims", type=int, nargs="+", default=DOWN_DIMS, help="U-Net widths (smoke checks)")
    args = ap.parse_args()
    try:
        import lerobot  # noqa: F401
    except ImportError:
        if not args.no_lerobot and not os.path.exists(args.lerobot_python):
            print(f"lerobot is not importable here nor with --lerobot-python {args.lerobot_python}: "
                  "measuring forcediff alone (--no-lerobot)", flush=True)
            args.no_lerobot = True
        if not args.no_lerobot:
            if os.environ.get("FORCEDIFF_BENCH_REEXEC"):
                sys.exit(f"lerobot is not importable with --lerobot-python {args.lerobot_python}")
            env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), FORCEDIFF_BENCH_REEXEC="1")
            sys.exit(subprocess.call([args.lerobot_python, __file__, *sys.argv[1:]], env=env))
    args.inference_only |= args.no_lerobot
    torch.set_num_threads(args.threads)
    DOWN_DIMS[:] = args.down_dims
    r = run(args)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(r, fh, indent=1)
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores, "
          f"{args.threads} threads")
    if args.no_lerobot:
        print("\n" + report_forcediff(r))
        return
    p, i = r["params"], r["inputs"]
    if p["lerobot"] != p["forcediff"] or i["lerobot"] != i["forcediff"]:
        print("WARNING: the two sides differ in parameter count or input sizes", file=sys.stderr)
    if not r["finite"]:
        print("WARNING: non-finite actions", file=sys.stderr)
    print()
    print(report(r))


if __name__ == "__main__":
    main()
