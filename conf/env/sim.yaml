# The embedded MuJoCo cabinet (forcediff/sim/env.py).
_target_: forcediff.sim.env.CabinetEnv
sensor_noise: true
