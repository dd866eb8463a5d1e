#!/usr/bin/env python3
"""Record teleoperated demonstrations through the shared rollout loop.

    python experiments/teleop.py robot=sim input=keyboard out=data/teleop.zarr n_demos=5
    python experiments/teleop.py robot=flexiv input=spacemouse out=data/real.zarr \\
        flexiv.serial_number=Rizon4-123456 flexiv.frames_file=frames.json flexiv.sensor_port=/dev/ttyACM0

Keyboard: W/S A/D R/F Q/E move (x, y, z, yaw), G suction on, H release, Enter done, Esc
discard (keys go to the operator window). SpaceMouse: push/twist to move, left button
suction on, right release, both buttons done. Episodes that exceed a force limit are ended
and discarded; with keep=success (default) only successful demos are stored.
``flexiv.standin=true`` dry-runs the robot path against the flexivrdk stand-in.
"""

import json

import hydra

from forcediff.sessions.config import TeleopConfig, register, to_dataclass

register()


@hydra.main(version_base=None, config_name="teleop")
def main(cfg) -> None:
    from forcediff.sessions.teleop import run_teleop

    report = run_teleop(to_dataclass(cfg, TeleopConfig))
    print(json.dumps({k: v for k, v in report.items() if k != "episodes"}))


if __name__ == "__main__":
    main()
