# @package _global_
# The paper: 100 demonstrations, 200 epochs, batch 64, paper-size UNet. Needs a GPU (days on a CPU).
scale_name: paper
task:
  n_demos: 100
  dataset_path: data/${task.name}_operator/demos_${task.n_demos}.zarr
  # The demonstrator: the operator, which sees only what the paper's teleoperator saw
  # (docs/expert.md); agent=oracle for the scripted expert with the simulator's state.
  agent:
    _target_: forcediff.operator.agent.OperatorAgent
data:
  batch_size: 64
training:
  num_epochs: 200
