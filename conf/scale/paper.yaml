# @package _global_
# The paper: 100 demonstrations, 200 epochs, batch 64, paper-size UNet. Needs a GPU (days on a CPU).
scale_name: paper
task:
  n_demos: 100
data:
  batch_size: 64
training:
  num_epochs: 200
