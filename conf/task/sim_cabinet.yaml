# The embedded MuJoCo cabinet; on first use the dataset is collected with the scripted expert.
name: sim_cabinet
source: sim
dataset_path: data/sim_cabinet/demos_${task.n_demos}.zarr
n_demos: 100
collect_workers: 2
collect_max_attempts: null   # null = 5 x missing + 10
collect_perturbation: null   # e.g. {p_chunk: 0.3, sigma: 0.006}: collect with perturbed execution (forcediff.perturbation)
only_successful: true
env:
  _target_: forcediff.sim.env.CabinetEnv
  sensor_noise: true
agent:
  _target_: forcediff.sim.expert.ScriptedExpert
