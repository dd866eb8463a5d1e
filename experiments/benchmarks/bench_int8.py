"""int8 weight-only inference kernels on this CPU: which product wins, per layer and per U-Net step.

Two tables, every variant interleaved in rounds (median kept; wall and process CPU seconds),
at each ``--threads`` count:

* one matrix product of the paper U-Net's largest shapes at batch 1 (rows = batch x the
  level's sequence length, inner size = in channels x kernel 5):
  ``fp32`` (``F.linear``), ``bf16`` (bf16 activations and weights), ``int8pack``
  (``torch._weight_int8pack_mm``, bf16 activations: what ``inference_dtype=int8`` runs),
  ``int8pack_fp32x`` (the same kernel fed fp32 activations), ``dequant_bf16`` (int8 -> bf16 per
  call, then a bf16 product), ``dequant_fp32`` (int8 -> fp32 per call, then an fp32 product),
  and, for reference only, ``dynamic_int8`` (fbgemm's dynamically quantised linear: int8
  *activations* too, so not weight-only);
* one denoising step of ``ConditionalUnet1D`` (default [512, 1024, 2048], batch 1) with
  ``set_inference_dtype`` None / bf16 / int8, and its max |Δ| against fp32.

Usage: ``python experiments/benchmarks/bench_int8.py [--threads 1 2 --rounds 5 --down-dims ...]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

import torch
import torch.nn.functional as F

from forcediff.model.quant import Int8Matrix
from forcediff.model.unet import ConditionalUnet1D

ACTION_DIM, HORIZON, COND_DIM = 8, 16, 2 * (64 + 14)


def timed(fn) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def rounds(fns: dict, n: int) -> dict[str, tuple[float, float]]:
    """Median (wall ms, CPU ms) of each function, interleaved over n rounds after one warm-up."""
    for f in fns.values():
        f()
    got = {k: [] for k in fns}
    for _ in range(n):
        for k, f in fns.items():
            got[k].append(timed(f))
    return {k: (1e3 * statistics.median(a for a, _ in v), 1e3 * statistics.median(b for _, b in v))
            for k, v in got.items()}


def layer_variants(n: int, m: int, k: int) -> dict:
    torch.manual_seed(0)
    w, x = torch.randn(m, k) / k ** 0.5, torch.randn(n, k)
    wb, xb = w.bfloat16(), x.bfloat16()
    mat = Int8Matrix.quantize(w)
    q, s32 = mat.q[:, :k], mat.scale.float()
    xpad = F.pad(x, (0, mat.q.shape[1] - k))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # torch's quantized tensors are deprecated
        qw = torch.quantize_per_channel(w, s32.double(), torch.zeros(m, dtype=torch.long), 0, torch.qint8)
        packed = torch.ops.quantized.linear_prepack(qw, None)
    return {
        "fp32": lambda: F.linear(x, w),
        "bf16": lambda: F.linear(xb, wb),
        "int8pack": lambda: mat.matmul(x),
        "int8pack_fp32x": lambda: torch._weight_int8pack_mm(xpad, mat.q, s32),
        "dequant_bf16": lambda: F.linear(xb, q.bfloat16() * mat.scale[:, None]),
        "dequant_fp32": lambda: F.linear(x, q.float()) * s32,
        "dynamic_int8": lambda: torch.ops.quantized.linear_dynamic(x, packed, True),
    }


def unet_variants(down_dims) -> tuple[dict, dict]:
    torch.manual_seed(0)
    net = ConditionalUnet1D(ACTION_DIM, COND_DIM, down_dims).eval()
    x, cond = torch.randn(1, HORIZON, ACTION_DIM), torch.randn(1, COND_DIM)
    with torch.no_grad():
        film = [f[0] for f in net.film_params(torch.tensor([50]), cond)]

    def step(dtype):
        def f():
            net.set_inference_dtype(dtype)
            with torch.no_grad():
                return net(x, None, None, film=film)
        return f

    fns = {"fp32": step(None), "bf16": step(torch.bfloat16), "int8": step(torch.int8)}
    ref = fns["fp32"]()
    err = {k: float((f() - ref).abs().max()) for k, f in fns.items()}
    return fns, err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--down-dims", type=int, nargs="+", default=[512, 1024, 2048])
    args = ap.parse_args()
    d = args.down_dims
    # (rows, outputs, inner) of the largest product at each level: a ResBlock conv, kernel 5
    shapes = [(HORIZON >> i, c, 5 * c) for i, c in enumerate(d)]
    load0 = os.getloadavg()
    print(f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}, "
          f"{os.cpu_count()} cores; load average {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f}\n", flush=True)
    layer_rows, step_rows = [], []
    for th in args.threads:
        torch.set_num_threads(th)
        for n, m, k in shapes:
            r = rounds(layer_variants(n, m, k), args.rounds)
            base = r["fp32"][1]
            layer_rows.append(f"| {th} | ({n}, {k}) x ({m}, {k})^T | " + " | ".join(
                f"{v[1]:.2f} ({base / v[1]:.2f}x)" for v in r.values()) + " |")
            print(layer_rows[-1], flush=True)
        fns, err = unet_variants(d)
        r = rounds(fns, args.rounds)
        step_rows.append(f"| {th} | " + " | ".join(
            f"{r[k][0]:.1f} / {r[k][1]:.1f} ({r['fp32'][1] / r[k][1]:.2f}x), max abs diff {err[k]:.1e}"
            for k in fns) + " |")
        print(step_rows[-1], flush=True)
        del fns
    load1 = os.getloadavg()
    names = list(layer_variants(2, 16, 16))
    print("\n| threads | product (rows, K) x (M, K)^T | " + " | ".join(names) + " |")
    print("| --- | --- |" + " --- |" * len(names))
    print("\n".join(layer_rows))
    print("\n(CPU ms per product, median; in brackets: fp32 / variant)\n")
    print(f"| threads | U-Net {d} step, batch 1: fp32 | bf16 | int8 |\n| --- | --- | --- | --- |")
    print("\n".join(step_rows))
    print("\n(wall ms / CPU ms, median; in brackets: fp32 CPU / variant CPU; max abs diff of the "
          f"step's output against fp32)\nload average at the end {load1[0]:.1f} {load1[1]:.1f} "
          f"{load1[2]:.1f}")


if __name__ == "__main__":
    main()
