# @package _global_
# tactile: the policy sees wrench=false, tactile=true (hidden modalities are zero-masked in training and evaluation)
modalities:
  wrench: false
  tactile: true
