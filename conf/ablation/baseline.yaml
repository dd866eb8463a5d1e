# @package _global_
# baseline: the policy sees wrench=false, tactile=false (hidden modalities are zero-masked in training and evaluation)
modalities:
  wrench: false
  tactile: false
