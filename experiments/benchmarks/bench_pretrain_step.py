"""One ``forcediff-pretrain`` training step (forward, backward, AdamW) of the camera or tactile
encoder, in the settings that decide its speed on a CPU: threads, OpenMP's wait policy, the
optimizer's kernel.

Each setting runs in its own process (``OMP_WAIT_POLICY`` is read when torch loads its OpenMP
runtime), the processes take turns for ``--rounds`` rounds, and each prints the median wall and
CPU seconds of its steps; the table also gives the step's arithmetic (torch's FLOP counter) and
its rate per CPU-second, and the load average before and after (the machine may be shared).

Usage: ``python experiments/benchmarks/bench_pretrain_step.py [--encoder camera] [--batch 64]
[--steps 3] [--rounds 3] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # this checkout's forcediff

SETTINGS = {
    "1 thread, fused AdamW": (1, "ACTIVE", True),
    "2 threads (spinning), for-loop AdamW": (2, "ACTIVE", False),
    "2 threads (spinning), fused AdamW": (2, "ACTIVE", True),
    "2 threads (sleeping), fused AdamW": (2, "PASSIVE", True),
}
"""name -> (threads, OMP_WAIT_POLICY, fused AdamW); the first but one was forcediff-pretrain's
setting before it set the wait policy and the fused optimizer."""


def worker(encoder: str, batch: int, steps: int, threads: int, fused: bool) -> dict:
    """Time ``steps`` training steps after one warm-up step; medians and the FLOPs of a step."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from forcediff.pretrain.training import EncoderWithHead
    from forcediff.tactile import TACTILE_IMAGE_SHAPE

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = EncoderWithHead(encoder, crop_size=(58, 58))
    shape = (3, 64, 64) if encoder == "camera" else (3, *TACTILE_IMAGE_SHAPE[:2])
    x = torch.rand(batch, *shape)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, fused=fused, foreach=None if fused else False)

    def step():
        loss = sum(v.pow(2).mean() for v in model(x).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    counter = FlopCounterMode(display=False)
    with counter:
        step()
    wall, cpu = [], []
    for _ in range(steps):
        w, c = time.perf_counter(), time.process_time()
        step()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu),
            "gflop": counter.get_total_flops() / 1e9}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", choices=("camera", "tactile"), default="camera")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--worker", nargs=2, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        out = worker(a.encoder, a.batch, a.steps, int(a.worker[0]), a.worker[1] == "1")
        print(json.dumps(out))
        return
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {k: [] for k in SETTINGS}
    for _ in range(a.rounds):
        for name, (threads, wait, fused) in SETTINGS.items():
            env = {**os.environ, "OMP_WAIT_POLICY": wait, "OMP_NUM_THREADS": str(threads)}
            cmd = [sys.executable, __file__, "--encoder", a.encoder, "--batch", str(a.batch),
                   "--steps", str(a.steps), "--worker", str(threads), "1" if fused else "0"]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
    load1 = os.getloadavg()[0]
    print(f"{a.encoder} encoder, batch {a.batch}, median of {a.rounds} rounds x {a.steps} steps; "
          f"load average {load0:.1f} -> {load1:.1f}\n")
    print("| setting | wall s / step | CPU s / step | GFLOP / CPU-s |\n| --- | ---: | ---: | ---: |")
    result = {"encoder": a.encoder, "batch": a.batch, "load_before": load0, "load_after": load1,
              "gflop_per_step": runs[next(iter(SETTINGS))][0]["gflop"], "settings": {}}
    for name, rs in runs.items():
        wall = statistics.median(r["wall_s"] for r in rs)
        cpu = statistics.median(r["cpu_s"] for r in rs)
        result["settings"][name] = {"wall_s": wall, "cpu_s": cpu}
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {result['gflop_per_step'] / cpu:.0f} |")
    print(f"\n{result['gflop_per_step']:.1f} GFLOP a step (torch.utils.flop_counter)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
