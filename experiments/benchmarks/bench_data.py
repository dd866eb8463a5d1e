"""Data-loading throughput: per-item DataLoader baseline vs batched in-RAM vs streaming.

Builds a synthetic replay buffer of 100 episodes x 600 steps (all schema keys; camera frames
are smooth random images shifted per step, so they compress like rendered frames) in a temp
directory, then prints samples/s at batch 64 and the ratio of each path to the baseline:

* per-item baseline: ``torch.utils.data.DataLoader(dataset, batch_size=64, shuffle=True)``,
  one ``__getitem__`` per sample + default collate (data in RAM);
* batched in-RAM: ``SequenceDataset.batches(64)`` (one vectorised gather per key);
* batched from disk: ``SequenceDataset(in_memory=False).get_batch`` (random windows, zarr);
* streaming: ``StreamingLoader`` (block shuffle, 8 episodes per block read from zarr).

Usage: ``python experiments/benchmarks/bench_data.py [--episodes 100 --steps 600 --batch 64]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch
from _synthetic import camera_buffer  # this folder's shared synthetic buffer

from forcediff.data.dataset import SequenceDataset, StreamingLoader


def rate(fn, n_batches: int, batch: int) -> tuple[float, float]:
    """(samples per wall second, samples per CPU second of this process, all threads)."""
    fn()  # warm-up
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n_batches):
        fn()
    return (n_batches * batch / (time.perf_counter() - t),
            n_batches * batch / max(time.process_time() - c, 1e-9))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    B = args.batch
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.zarr")
        t = time.perf_counter()
        camera_buffer(path, args.episodes, args.steps).close()
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        ds = SequenceDataset(path)
        t_load = time.perf_counter() - t
        print(f"buffer: {args.episodes} episodes x {args.steps} steps, {len(ds)} windows; "
              f"built in {t_build:.1f} s, loaded into RAM in {t_load:.1f} s")

        dl = torch.utils.data.DataLoader(ds, batch_size=B, shuffle=True, num_workers=0)
        it = iter(dl)
        itb = iter(ds.batches(B, seed=0))
        disk = SequenceDataset(path, in_memory=False)
        rng = np.random.default_rng(0)
        sl = StreamingLoader(path, B, episodes_per_block=8, seed=0)
        its = iter(sl)
        per_block = int(np.ceil(8 * (args.steps - 7) / B))  # batches between block loads
        paths = {
            "base": (lambda: next(it), max(10, args.batches // 5)),
            "ram": (lambda: next(itb), args.batches),
            "disk": (lambda: disk.get_batch(rng.integers(0, len(disk), B)), 3),
            "stream": (lambda: next(its), min(per_block * 2, (len(sl) - 2) // args.rounds)),
        }
        # interleave the paths in rounds and keep each one's median, so load from other
        # processes on the machine hits every path alike
        results = {k: [] for k in paths}
        for _ in range(args.rounds):
            for k, (fn, n) in paths.items():
                results[k].append(rate(fn, n, B))
        wall = {k: float(np.median([r[0] for r in v])) for k, v in results.items()}
        cpu = {k: float(np.median([r[1] for r in v])) for k, v in results.items()}

    names = {"base": "per-item DataLoader (baseline)", "ram": "batched, in RAM",
             "disk": "batched random windows, from disk", "stream": "streaming (block shuffle), disk"}
    print(f"\n| path (batch {B}) | samples/s (wall) | x baseline | samples per CPU-s | x baseline |\n"
          "| --- | ---: | ---: | ---: | ---: |")
    for k, name in names.items():
        print(f"| {name} | {wall[k]:,.0f} | {wall[k] / wall['base']:.1f} | {cpu[k]:,.0f} | "
              f"{cpu[k] / cpu['base']:.1f} |")
    print(f"\n(median of {args.rounds} interleaved rounds; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores; CPU-s counts every thread of this process)")


if __name__ == "__main__":
    main()
