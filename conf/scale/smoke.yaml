# @package _global_
# Smoke: a handful of demonstrations and a small UNet (the same two ResNet-18 encoders), so that
# the whole command, first-use collection with the expert included, finishes in minutes on a
# 2-core CPU. Training is capped at 3 x 30 steps of batch 32 in fp32.
scale_name: smoke
task:
  n_demos: 4
  # Departure for speed only: sparser shelves (16-20 obstacles instead of the paper's 25-28), on
  # which the scripted expert succeeds in seconds; kept apart from paper-density collections.
  dataset_path: data/${task.name}_sparse/demos_${task.n_demos}.zarr
  env:
    n_obstacles: [16, 20]
data:
  batch_size: 32
  val_fraction: 0.25
training:
  num_epochs: 3
  max_steps_per_epoch: 30
  val_max_batches: 8
  lr_warmup_steps: 10
  bf16: false  # fp32: bf16 autocast is tens of times slower on CPUs without native bf16 (AVX2-only)
policy:
  down_dims: [32, 64, 128]
