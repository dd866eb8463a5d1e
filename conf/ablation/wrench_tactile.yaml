# @package _global_
# wrench_tactile: the policy sees wrench=true, tactile=true (hidden modalities are zero-masked in training and evaluation)
modalities:
  wrench: true
  tactile: true
