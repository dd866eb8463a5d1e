"""One training step against its compute floor, measured in one run.

The step is the trainer's (``forcediff.workspace.train``): loss (observation encoders + U-Net),
backward, gradient clipping, fused AdamW, EMA update, on a random batch of raw schema
observations. Reported, all from the same process:

* **step time**: median wall seconds of ``--steps`` steps after a warm-up, and the split by
  phase (forward / backward / clip / optimiser / EMA, timed around each call);
* **profile**: the step's self CPU time under ``torch.profiler``, by kind of operator
  (convolution, matmul, GroupNorm, activations, optimiser, copies and layout, other);
* **components**: the camera encoder, the tactile encoder and the U-Net run alone, forward and
  backward, on the inputs the step gives them (captured by hooks): wall time and FLOPs;
* **data**: one batch of the batched in-RAM loader (``SequenceDataset.batches``) from a small
  synthetic buffer;
* **floor**: every convolution and linear layer of the step, run alone forward on its own
  input shape in the step's dtype (channels-last where the step uses it), gives that shape's
  throughput; the floor is the step's forward FLOPs of each shape divided by its throughput,
  times 3 (backward = 2x forward at the same rate). The ratio step / floor is what is left to win.

Configurations: ``pinned`` (two ResNet-18s at the 116² crop of the 128² camera, U-Net [32, 64,
128]; the throughput issue's pinned benchmark) and ``desk`` (``conf/scale/desk.yaml``: camera
resized to 64², cropped to 58², U-Net [128, 256, 512]). ``--dtype auto`` trains under bf16
autocast where the CPU has native bf16 (AVX-512 BF16 or AMX), else in fp32 (bf16 without it is
emulated and many times slower).

    python experiments/benchmarks/bench_train_step.py [--config desk --batch 64 --steps 5 --threads 2]

``--compare-frozen`` measures instead, in one run on the same batch and weights, the
end-to-end step (both ResNet-18s train) and the step of a policy with both encoders frozen
(``policy.freeze_camera``, ``policy.freeze_tactile``) that reads their cached features
(:mod:`forcediff.model.feature_cache`), and the one-off cost of the cache (frames encoded per
second); ``--json`` then holds ``end_to_end_step_s``, ``frozen_step_s`` and their ratio, and the
same for the process's CPU seconds per step (``*_cpu_s``: on a machine shared with other jobs
the wall times stretch with the load, the CPU seconds much less).

    python experiments/benchmarks/bench_train_step.py --config desk --compare-frozen [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from bench_policy import forcediff_batch  # noqa: E402  (random raw schema batch, same shapes)

CONFIGS = {
    "pinned": {"down_dims": [32, 64, 128], "crop_size": [116, 116]},
    "desk": {"down_dims": [128, 256, 512], "camera_resize": [64, 64], "crop_size": [58, 58]},
}
"""The policy of each configuration (both with the camera and tactile ResNet-18s)."""
OP_KINDS = (
    ("convolution", ("conv", "mkldnn_convolution")),
    ("matmul", ("addmm", "::mm", "bmm", "linear", "matmul", "baddbmm")),
    ("GroupNorm", ("group_norm",)),
    ("activations", ("relu", "mish", "silu", "softplus", "tanh", "sigmoid", "threshold")),
    ("optimiser", ("adam", "_foreach", "lerp", "addcdiv", "addcmul", "sqrt")),
    ("copies and layout", ("copy_", "contiguous", "to_copy", "clone", "cat", "stack", "permute",
                           "empty_like", "fill_", "zero_", "index")),
)
"""Operator kinds of the profile, matched in this order on the aten op's name."""


def native_bf16() -> bool:
    """The CPU has native bf16 arithmetic (AVX-512 BF16 or AMX), from /proc/cpuinfo."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def build(config: str, bf16: bool, **policy_kw):
    """(policy, optimiser, EMA, grad-clip norm) exactly as the trainer makes them."""
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.ema import EMAModel
    from forcediff.model.policy import DiffusionPolicy
    from forcediff.workspace.config import TrainingConfig
    from forcediff.workspace.train import make_optimizer

    torch.manual_seed(0)
    policy = DiffusionPolicy({"wrench": True, "tactile": True}, **CONFIGS[config], **policy_kw)
    policy.set_normalizer(Normalizer().fit(synthetic_episode(200, seed=0)))
    policy.train_bf16 = bf16
    policy.train()
    tc = TrainingConfig()
    return policy, make_optimizer(policy.parameters(), tc), EMAModel(policy), tc.grad_clip_norm


def phases(policy, opt, ema, clip, batch) -> dict[str, float]:
    """One trainer step, wall seconds of each phase."""
    t0 = time.perf_counter()
    loss = policy.compute_losses(batch)["loss"]
    t1 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    if clip is not None:
        torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
    t3 = time.perf_counter()
    opt.step()
    t4 = time.perf_counter()
    ema.step(policy)
    t5 = time.perf_counter()
    return {"forward": t1 - t0, "backward": t2 - t1, "clip": t3 - t2, "optimiser": t4 - t3, "ema": t5 - t4,
            "step": t5 - t0}


def op_kind(name: str) -> str:
    n = name.lower()
    for kind, keys in OP_KINDS:
        if any(k in n for k in keys):
            return kind
    return "other"


def profile(policy, opt, ema, clip, batch, steps: int = 2) -> dict[str, float]:
    """Self CPU milliseconds per step of each operator kind."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            phases(policy, opt, ema, clip, batch)
    out: dict[str, float] = defaultdict(float)
    for e in prof.key_averages():
        if e.key.startswith("aten::") or e.key.startswith("mkldnn") or "Optimizer" in e.key:
            out[op_kind(e.key)] += e.self_cpu_time_total / 1e3 / steps
        elif "autograd" not in e.key and "ProfilerStep" not in e.key:
            out["other"] += e.self_cpu_time_total / 1e3 / steps
    return dict(out)


class Captured:
    """Inputs of the camera encoder, tactile encoder and U-Net in one forward (hooks), and the
    input shape of every convolution and linear layer (for the floor)."""

    def __init__(self, policy):
        self.inputs: dict[str, tuple] = {}
        self.layers: dict[tuple, list] = {}
        self.handles = []
        enc = policy.obs_encoder
        parts = {"camera encoder": enc.camera, "U-Net": policy.unet}
        if getattr(enc, "tactile", None) is not None:
            parts["tactile encoder"] = enc.tactile
        self.parts = parts
        for name, mod in parts.items():
            self.handles.append(mod.register_forward_pre_hook(self._keep(name), with_kwargs=True))
        for mod in policy.modules():
            if isinstance(mod, (torch.nn.Conv1d, torch.nn.Conv2d, torch.nn.Linear)):
                self.handles.append(mod.register_forward_pre_hook(self._layer))

    def _keep(self, name):
        def hook(mod, args, kwargs):
            if name not in self.inputs:
                self.inputs[name] = (tuple(a.detach().clone() if torch.is_tensor(a) else a for a in args),
                                     dict(kwargs))
        return hook

    def _layer(self, mod, args):
        x = args[0]
        key = (id(mod), tuple(x.shape), x.is_contiguous(memory_format=torch.channels_last) and x.dim() == 4)
        self.layers.setdefault(key, [mod, x.detach().clone(), 0])[2] += 1

    def remove(self):
        for h in self.handles:
            h.remove()


def timed(fn, n: int = 3) -> float:
    fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def flops_of(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def component(mod, args, kwargs, bf16: bool) -> tuple[float, int]:
    """(wall seconds, FLOPs) of ``mod`` forward + backward alone on its captured inputs."""
    def run():
        autocast = bf16 and getattr(mod, "allow_autocast", True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = mod(*args, **kwargs)
        out = out[0] if isinstance(out, (tuple, list)) else out
        out.float().square().mean().backward()
    mod.zero_grad(set_to_none=True)
    t = timed(run)
    f = flops_of(run)
    mod.zero_grad(set_to_none=True)
    return t, f


def floor(captured: Captured, bf16: bool) -> tuple[float, int, list[dict]]:
    """(floor seconds of the whole step, forward FLOPs of its convs and linears, per-shape rows)."""
    rows, total_s, total_f = [], 0.0, 0
    for (_, shape, cl), (mod, x, count) in captured.layers.items():
        def fwd(mod=mod, x=x):
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                mod(x)
        f = flops_of(fwd)
        if f == 0:
            continue
        t = timed(fwd, 5)
        total_s += 3 * count * t
        total_f += count * f
        rows.append({"layer": type(mod).__name__, "input": list(shape), "channels_last": cl, "calls": count,
                     "gflop": f / 1e9, "ms": t * 1e3, "gflops": f / t / 1e9})
    return total_s, total_f, rows


def data_batch_ms(batch: int) -> float:
    """Milliseconds for one batch of the batched in-RAM loader (small synthetic buffer)."""
    from bench_data import build as build_buffer

    from forcediff.data.dataset import SequenceDataset

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.zarr")
        build_buffer(path, 10, 300).close()
        it = iter(SequenceDataset(path).batches(batch, seed=0))
        return timed(lambda: next(it), 10) * 1e3


def run(args) -> dict:
    bf16 = native_bf16() if args.dtype == "auto" else args.dtype == "bf16"
    torch.set_num_threads(args.threads)
    policy, opt, ema, clip = build(args.config, bf16)
    batch = forcediff_batch(args.batch)
    res = {"config": args.config, "dtype": "bf16 autocast" if bf16 else "fp32", "batch": args.batch,
           "threads": args.threads, "load_before": os.getloadavg()[0]}
    cap = Captured(policy)
    phases(policy, opt, ema, clip, batch)                       # warm-up, captures the inputs
    cap.remove()
    steps = [phases(policy, opt, ema, clip, batch) for _ in range(args.steps)]
    res["phases_s"] = {k: statistics.median(s[k] for s in steps) for k in steps[0]}
    res["step_s"] = res["phases_s"]["step"]
    res["step_flops"] = flops_of(lambda: phases(policy, opt, ema, clip, batch))
    res["profile_ms"] = profile(policy, opt, ema, clip, batch)
    res["components"] = {}
    for name, mod in cap.parts.items():
        a, kw = cap.inputs[name]
        t, f = component(mod, a, kw, bf16)
        res["components"][name] = {"s": t, "gflop": f / 1e9}
    res["data_ms"] = data_batch_ms(args.batch)
    fl_s, fl_f, rows = floor(cap, bf16)
    res.update(floor_s=fl_s, floor_fwd_gflop=fl_f / 1e9, floor_rows=rows, ratio=res["step_s"] / fl_s)
    res["load_after"] = os.getloadavg()[0]
    return res


def cached_batch(policy, batch: dict) -> tuple[dict, float]:
    """(the batch with the frozen encoders' features in place of its images, seconds per frame
    to compute them: the cache's one-off cost), features from the cache's own encoder path."""
    from forcediff.model.feature_cache import encode_frames
    from forcediff.model.frozen import CAMERA_FEATURE, TACTILE_FEATURE

    b, t = batch["camera"].shape[:2]
    out = {k: v for k, v in batch.items() if k not in ("camera", "tactile")}
    t0 = time.perf_counter()
    cam = encode_frames(policy, "camera", batch["camera"].flatten(0, 1).numpy())
    tac = encode_frames(policy, "tactile", batch["tactile"].flatten(0, 1).numpy())
    per_frame = (time.perf_counter() - t0) / (b * t)
    out[CAMERA_FEATURE] = torch.from_numpy(cam).reshape(b, t, *cam.shape[1:])
    out[TACTILE_FEATURE] = torch.from_numpy(tac).reshape(b, t, -1)
    return out, per_frame


def compare_frozen(args) -> dict:
    """End-to-end step against the frozen-encoder step on cached features, same run and weights."""
    bf16 = native_bf16() if args.dtype == "auto" else args.dtype == "bf16"
    torch.set_num_threads(args.threads)
    batch = forcediff_batch(args.batch)
    res = {"config": args.config, "dtype": "bf16 autocast" if bf16 else "fp32", "batch": args.batch,
           "threads": args.threads, "steps": args.steps, "load_before": os.getloadavg()[0]}
    full = build(args.config, bf16)
    frozen = build(args.config, bf16, freeze_camera=True, freeze_tactile=True)
    frozen[0].load_state_dict(full[0].state_dict())
    fbatch, per_frame = cached_batch(frozen[0], batch)
    rows, cpu = {}, {}
    for name, (policy, opt, ema, clip), data in (("end_to_end", full, batch), ("frozen", frozen, fbatch)):
        phases(policy, opt, ema, clip, data)                         # warm-up
        steps, cpu_s = [], []
        for _ in range(args.steps):
            c0 = time.process_time()
            steps.append(phases(policy, opt, ema, clip, data))
            cpu_s.append(time.process_time() - c0)
        rows[name] = {k: statistics.median(st[k] for st in steps) for k in steps[0]}
        cpu[name] = statistics.median(cpu_s)
    res.update(end_to_end_step_cpu_s=cpu["end_to_end"], frozen_step_cpu_s=cpu["frozen"],
               speedup_cpu=cpu["end_to_end"] / cpu["frozen"])
    res.update(end_to_end_phases_s=rows["end_to_end"], frozen_phases_s=rows["frozen"],
               end_to_end_step_s=rows["end_to_end"]["step"], frozen_step_s=rows["frozen"]["step"],
               cache_s_per_frame=per_frame, trainable_params={
                   "end_to_end": sum(p.numel() for p in full[0].parameters() if p.requires_grad),
                   "frozen": sum(p.numel() for p in frozen[0].parameters() if p.requires_grad)})
    res["speedup"] = res["end_to_end_step_s"] / res["frozen_step_s"]
    res["load_after"] = os.getloadavg()[0]
    return res


def report_frozen(r: dict) -> str:
    lines = [f"{r['config']} configuration, batch {r['batch']}, {r['dtype']}, {r['threads']} threads, "
             f"median of {r['steps']} steps; load average {r['load_before']:.1f} -> "
             f"{r['load_after']:.1f}", "",
             "| phase | end-to-end s | frozen encoders, cached features s |", "| --- | --- | --- |"]
    lines += [f"| {k} | {v:.3f} | {r['frozen_phases_s'][k]:.3f} |"
              for k, v in r["end_to_end_phases_s"].items()]
    lines += ["", f"trainable parameters: {r['trainable_params']['end_to_end'] / 1e6:.1f} M end-to-end, "
              f"{r['trainable_params']['frozen'] / 1e6:.1f} M frozen; the cache costs "
              f"{r['cache_s_per_frame'] * 1e3:.1f} ms per frame once", "",
              f"end-to-end step {r['end_to_end_step_s']:.3f} s, frozen step {r['frozen_step_s']:.3f} s: "
              f"**{r['speedup']:.1f}x**; CPU seconds of this process (all threads; less sensitive "
              f"to other load) {r['end_to_end_step_cpu_s']:.2f} vs {r['frozen_step_cpu_s']:.2f}: "
              f"**{r['speedup_cpu']:.1f}x**"]
    return "\n".join(lines)


def report(r: dict) -> str:
    lines = [f"{r['config']} configuration, batch {r['batch']}, {r['dtype']}, {r['threads']} threads; "
             f"load average {r['load_before']:.1f} -> {r['load_after']:.1f}", "",
             "| phase | s |", "| --- | --- |"]
    lines += [f"| {k} | {v:.3f} |" for k, v in r["phases_s"].items()]
    tot = sum(r["profile_ms"].values())
    lines += ["", "| operator kind (profiler, self CPU) | ms per step | share |", "| --- | --- | --- |"]
    for k, v in sorted(r["profile_ms"].items(), key=lambda kv: -kv[1]):
        lines.append(f"| {k} | {v:.0f} | {v / tot:.0%} |")
    lines += ["", "| component alone (forward + backward) | s | GFLOP | GFLOP/s |",
              "| --- | --- | --- | --- |"]
    for k, v in r["components"].items():
        lines.append(f"| {k} | {v['s']:.3f} | {v['gflop']:.1f} | {v['gflop'] / v['s']:.0f} |")
    lines.append(f"| data: one batch, in-RAM loader | {r['data_ms'] / 1e3:.4f} | | |")
    lines += ["", f"step: {r['step_s']:.3f} s, {r['step_flops'] / 1e9:.1f} GFLOP counted "
              f"({r['step_flops'] / 1e9 / r['step_s']:.0f} GFLOP/s); convolutions and linears "
              f"{r['floor_fwd_gflop']:.1f} GFLOP forward; floor (3 x forward at each shape's own "
              f"measured rate) {r['floor_s']:.3f} s; step / floor = **{r['ratio']:.2f}x**"]
    slow = sorted(r["floor_rows"], key=lambda x: -x["ms"] * x["calls"])[:8]
    lines += ["", "| costliest shapes (forward alone) | input | calls | GFLOP | ms | GFLOP/s |",
              "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {x['layer']}{' (channels-last)' if x['channels_last'] else ''} | {x['input']} "
              f"| {x['calls']} | {x['gflop']:.2f} | {x['ms']:.1f} | {x['gflops']:.0f} |" for x in slow]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", choices=sorted(CONFIGS), default="desk")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtype", choices=("auto", "fp32", "bf16"), default="auto")
    ap.add_argument("--json", default=None, help="also write the raw results here")
    ap.add_argument("--compare-frozen", action="store_true",
                    help="end-to-end step against the frozen-encoder step on cached features")
    args = ap.parse_args()
    r = compare_frozen(args) if args.compare_frozen else run(args)
    print(report_frozen(r) if args.compare_frozen else report(r))
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
