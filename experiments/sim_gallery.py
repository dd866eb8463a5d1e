"""Look at the simulator: eye-in-hand frames, a tactile image during a push, the scene
schematic and an external-view mp4 (overhead | eye-in-hand | tactile) of a scripted sweep.

    python experiments/sim_gallery.py --out outputs/sim_gallery [--seed 3] [--steps 160]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from forcediff.schema import make_action  # noqa: E402


def _save(path: Path, rgb: np.ndarray, scale: int = 1) -> None:
    if scale != 1:
        rgb = cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale),
                         interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), rgb[:, :, ::-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="outputs/sim_gallery")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--steps", type=int, default=160)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from forcediff.analysis.video import side_by_side, write_mp4
    from forcediff.sim import CabinetEnv, render_schematic
    from forcediff.sim.calibration import custom_scene, move_to
    from forcediff.tactile import tactile_image

    render_schematic(args.seed, out / "schematic.png")
    # 1) eye-in-hand frames and an mp4 of a scripted sweep into the clutter
    env = CabinetEnv(sensor_noise=True, render_size=(384, 384))
    obs, info = env.reset(seed=args.seed)
    _save(out / "eye_in_hand_home.png", obs["camera"], 3)
    _save(out / "front_view.png", env.render_view("front"))
    frames = []
    for i in range(args.steps):
        x = min(-0.12 + 0.0035 * i, 0.40)
        y = 0.035 * np.sin(2 * np.pi * i / 50.0)
        yaw = 0.3 * np.sin(2 * np.pi * i / 50)
        obs, _, term, trunc, info = env.step(make_action([x, y, 0.06], yaw, False))
        tac = cv2.resize(tactile_image(obs["tactile"]), (96, 384), interpolation=cv2.INTER_NEAREST)
        frames.append(side_by_side(env.render(), obs["camera"], tac, height=384))
        if i in (40, 80):
            _save(out / f"eye_in_hand_step{i}.png", obs["camera"], 3)
        if term or trunc:
            print(f"sweep ended at step {i}: {info['outcome']}")
            break
    write_mp4(out / "sweep.mp4", frames, fps=10)
    _save(out / "sweep_last_frame.png", frames[-1])
    env.close()

    # 2) a tactile image during a push: a tea box pressed against the left face
    env = CabinetEnv(sensor_noise=False, camera=True)
    env.reset(seed=0, options={"scene": custom_scene([("red_small_can", 0.49, -0.15),
                                                      ("yellow", 0.2, 0.19 - 0.0383)])})
    y_face = 0.19 - 2 * 0.0383
    move_to(env, [-0.05, y_face - 0.0225, 0.06], speed=0.2)
    move_to(env, [0.234, y_face - 0.0225, 0.06], speed=0.2)
    obs, info = move_to(env, [0.234, y_face - 0.0075, 0.06], speed=0.02, settle=10)[-1]
    sp = env.privileged()["setpoint"]
    for k in range(4):  # slide down a little: shear up the end-effector (G rises)
        obs, _, _, _, info = env.step(make_action([sp[0], sp[1], sp[2] - 0.003 * (k + 1)], 0, False))
    img = tactile_image(info["privileged"]["tactile_true"])
    _save(out / "tactile_push.png", img, 16)
    _save(out / "eye_in_hand_push.png", obs["camera"], 3)
    peak = np.linalg.norm(info["privileged"]["tactile_true"], axis=-1).max()
    print(f"push: wrench {np.round(info['privileged']['wrench_true'][:3], 2)} N, "
          f"peak taxel {peak:.2f} N")
    env.close()
    print(f"wrote {sorted(p.name for p in out.iterdir())} to {out}")


if __name__ == "__main__":
    main()
