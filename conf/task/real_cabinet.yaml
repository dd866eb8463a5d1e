# Demonstrations recorded on the Flexiv Rizon (experiments/teleop.py robot=flexiv out=...).
# Nothing is collected automatically: the buffer must exist.
name: real_cabinet
source: real
dataset_path: data/real_cabinet/demos.zarr
n_demos: 0            # 0 = every episode in the buffer
collect_workers: 1
collect_max_attempts: null
only_successful: true
env: null
agent: null
