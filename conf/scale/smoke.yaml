# @package _global_
# Smoke: a handful of demonstrations and a small UNet, so that the whole command, first-use
# collection with the expert included, finishes in minutes on a 2-core CPU.
scale_name: smoke
task:
  n_demos: 5
data:
  batch_size: 32
  val_fraction: 0.2
training:
  num_epochs: 3
  lr_warmup_steps: 10
  bf16: true
policy:
  down_dims: [32, 64, 128]
