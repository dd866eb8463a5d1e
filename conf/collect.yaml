# python experiments/collect_sim_demos.py n_demos=100 out=data/sim_demos.zarr
defaults:
  - agent: expert
  - env: sim
  - _self_

task: sim_cabinet
n_demos: 100
out: null            # default: data/<task>/demos_<n_demos>.zarr (keyed by task and size)
workers: auto        # one process per core; 1 = in this process
max_attempts: null   # default 5 x missing + 10; reaching it stops with an error
keep: success        # the paper's rule: only successful demonstrations enter the buffer
progress: true

hydra:
  job:
    chdir: false
  run:
    dir: outputs/collect/${now:%Y-%m-%d_%H-%M-%S}
