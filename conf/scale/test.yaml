# @package _global_
# Test: tiny everything, seconds per run (used by the test suite on tiny buffers).
scale_name: test
task:
  n_demos: 3
  collect_workers: 1
data:
  batch_size: 4
  val_fraction: 0.34
training:
  num_epochs: 2
  lr_warmup_steps: 2
  max_steps_per_epoch: 2
  val_max_batches: 2
  num_threads: 1
logging:
  progress_bar: false
policy:
  down_dims: [16, 32]
  crop_size: [32, 32]
