# @package _global_
# The paper: 100 demonstrations, 200 epochs, batch 64, paper-size UNet. Needs a GPU (days on a CPU).
scale_name: paper
task:
  n_demos: 100
  dataset_path: data/${task.name}_operator/demos_${task.n_demos}.zarr
  # The demonstrator: the operator, which sees only what the paper's teleoperator saw
  # (docs/expert.md); task.agent._target_=forcediff.sim.expert.ScriptedExpert for the oracle.
  # (The operator was tuned at the desk arm's 1000 N/m. At this scale's 3000 N/m and 25-28
  # obstacles it retrieved 1 of 10 training scenes, 6 ended by excessive force: docs/expert.md.)
  agent:
    _target_: forcediff.operator.agent.OperatorAgent
data:
  batch_size: 64
training:
  num_epochs: 200
