"""Simulator speed: control steps per second on one core, with and without the eye-in-hand
camera, and the cost split (physics / sensors / render / other).

The workload is a scripted sweep into the clutter (advance along a sinusoid in y, 2.5 cm/s
forward), the contact-rich part of an episode. The peer is real time (10 control steps/s).

    OMP_NUM_THREADS=1 python experiments/benchmarks/bench_sim.py [--steps 300] [--seeds 3]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe (software GL): one core

import numpy as np  # noqa: E402

from forcediff.schema import CONTROL_HZ, make_action  # noqa: E402


def sweep_action(i: int) -> np.ndarray:
    """Scripted sweep: forward 2.5 cm/s from home, weaving ±4 cm in y with period 4 s."""
    x = min(-0.12 + 0.0025 * i, 0.42)
    y = 0.04 * np.sin(2 * np.pi * i / 40.0)
    return make_action([x, y, 0.06], 0.15 * np.sin(2 * np.pi * i / 40.0), False)


def run(camera: bool, steps: int, seeds: int) -> dict:
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=True, camera=camera)
    tot = {"physics": 0.0, "sensors": 0.0, "render": 0.0, "wall": 0.0, "cpu": 0.0, "steps": 0}
    contacts = []
    for s in range(seeds):
        env.reset(seed=s)
        env.timing.update(physics=0.0, sensors=0.0, render=0.0, steps=0)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(steps):
            _, _, term, trunc, info = env.step(sweep_action(i))
            contacts.append(info["privileged"]["n_contacts"])
            if term or trunc:
                break
        tot["wall"] += time.perf_counter() - t0
        tot["cpu"] += time.process_time() - c0
        for k in ("physics", "sensors", "render", "steps"):
            tot[k] += env.timing[k]
    env.close()
    n = tot["steps"]
    return {"steps_per_s": n / tot["wall"], "steps_per_cpu_s": n / tot["cpu"],
            "ms_physics": 1e3 * tot["physics"] / n, "ms_sensors": 1e3 * tot["sensors"] / n,
            "ms_render": 1e3 * tot["render"] / n,
            "ms_other": 1e3 * (tot["wall"] - tot["physics"] - tot["sensors"] - tot["render"]) / n,
            "ms_total": 1e3 * tot["wall"] / n, "mean_contacts": float(np.mean(contacts)), "n": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    from forcediff.sim import GL_BACKEND

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
          f"MUJOCO_GL={GL_BACKEND}, {args.seeds} scenes x {args.steps} control steps, "
          f"mean over all steps; peer = real time ({CONTROL_HZ:g} steps/s)")
    print("| mode | control steps/s (wall) | per CPU-s | x real time | physics ms | sensors ms | render ms | "
          "other ms | total ms | mean contacts |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for camera in (True, False):
        r = run(camera, args.steps, args.seeds)
        name = "with camera (128x128)" if camera else "physics only"
        print(f"| {name} | {r['steps_per_s']:.0f} | {r['steps_per_cpu_s']:.0f} | "
              f"{r['steps_per_s'] / CONTROL_HZ:.1f} | "
              f"{r['ms_physics']:.2f} | {r['ms_sensors']:.2f} | {r['ms_render']:.2f} | "
              f"{r['ms_other']:.2f} | {r['ms_total']:.2f} | {r['mean_contacts']:.0f} |")


if __name__ == "__main__":
    main()
