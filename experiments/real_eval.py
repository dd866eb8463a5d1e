#!/usr/bin/env python3
"""The paper's real-robot evaluation: every policy on the same evaluation scenes.

    python experiments/real_eval.py 'checkpoints=[ck/baseline.pt,ck/wrench_tactile.pt]' \\
        robot=flexiv flexiv.serial_number=Rizon4-123456 flexiv.frames_file=frames.json \\
        n_scenes=40 out=outputs/real_eval

For each evaluation seed the scene is printed and its schematic saved
(OUT/scenes/scene_<seed>.png); the operator populates the shelf before each policy and
confirms the outcome where it cannot be sensed (excessive force and timeout are detected
automatically). Records and summaries have the format eval.py writes, so the same analysis
and notebook apply. resume=true (default) skips finished (policy, scene) pairs.
"""

import hydra

from forcediff.sessions.config import RealEvalConfig, register, to_dataclass

register()


@hydra.main(version_base=None, config_name="real_eval")
def main(cfg) -> None:
    from forcediff.sessions.real_eval import run_real_eval

    summaries = run_real_eval(to_dataclass(cfg, RealEvalConfig))
    for name, s in summaries.items():
        print(name, {k: s[k] for k in s if k in ("n", "success", "timeout", "excessive_force", "fault")})


if __name__ == "__main__":
    main()
