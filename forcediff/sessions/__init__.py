"""Sessions with a person in the loop, on the simulator or the robot: teleoperation
(:mod:`~forcediff.sessions.teleop`), deployment (:mod:`~forcediff.sessions.deploy`) and the
real evaluation (:mod:`~forcediff.sessions.real_eval`), their configs
(:mod:`~forcediff.sessions.config`) and the operator's side (:mod:`~forcediff.sessions.operator`).
The CLIs in ``experiments/`` only parse config and call these."""
