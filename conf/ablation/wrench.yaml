# @package _global_
# wrench: the policy sees wrench=true, tactile=false (hidden modalities are zero-masked in training and evaluation)
modalities:
  wrench: true
  tactile: false
