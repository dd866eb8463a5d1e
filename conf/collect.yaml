# python experiments/collect_sim_demos.py n_demos=100 out=data/sim_demos.zarr
defaults:
  - agent: operator
  - env: sim
  - _self_
  - override hydra/job_logging: forcediff   # conf/hydra/job_logging/forcediff.yaml

task: sim_cabinet
n_demos: 100
out: null            # default: data/<task>/demos_<n_demos>.zarr (keyed by task and size)
workers: auto        # one process per core; 1 = in this process
max_attempts: null   # default 5 x missing + 10; reaching it stops with an error
keep: success        # the paper's rule: only successful demonstrations enter the buffer
perturbation: null   # e.g. '{p_chunk: 0.3, sigma: 0.006}': execute with random chunk offsets, record the expert's commands (docs/sim.md)
progress: true

hydra:
  help:
    app_name: forcediff-collect (python experiments/collect_sim_demos.py)
    template: |-
      Collect simulated demonstrations into a replay buffer; only successful attempts are kept
      (resumable: running it again tops the buffer up to n_demos).

        python experiments/collect_sim_demos.py n_demos=100 [out=PATH] [key=value ...]  (or: forcediff-collect ...)

      Config groups (group=option):
        agent   operator (default: sees only the observations, conf/agent/operator.yaml),
                oracle (the scripted expert with the simulator's state, conf/agent/oracle.yaml)
        env     sim (the MuJoCo cabinet, conf/env/sim.yaml)

      Keys (conf/collect.yaml):

      $CONFIG
  job:
    chdir: false
  run:
    dir: outputs/collect/${now:%Y-%m-%d_%H-%M-%S}
