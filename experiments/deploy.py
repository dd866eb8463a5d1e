#!/usr/bin/env python3
"""Run a trained policy on the arm (or the simulator) through the shared rollout loop.

    python experiments/deploy.py checkpoint=PATH robot=flexiv flexiv.serial_number=Rizon4-123456 \\
        flexiv.frames_file=frames.json scene=3
    python experiments/deploy.py checkpoint=PATH robot=sim scene=3

10 Hz control; the environment's ImpulseMonitor stops the arm when a limit is exceeded;
inference runs on a background thread while the current chunk executes (overlap=true), a
late chunk skipping the steps already past.
"""

import hydra

from forcediff.sessions.config import DeployConfig, register, to_dataclass

register()


@hydra.main(version_base=None, config_name="deploy")
def main(cfg) -> None:
    from forcediff.sessions.deploy import run_deploy

    run_deploy(to_dataclass(cfg, DeployConfig))


if __name__ == "__main__":
    main()
