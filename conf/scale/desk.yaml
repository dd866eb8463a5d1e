# @package _global_
# Desk: the paper's study on one 2-core desktop CPU (no GPU). The same observations, the four
# modality masks, both ResNet-18 encoders, DDPM training and DDIM-10 sampling as scale=paper.
# Departures, each with its reason (docs/desk_scale.md has the measured effect of each):
scale_name: desk
task:
  n_demos: 100                 # the paper's count, all of them trained on ...
  n_val_demos: 10              # ... validation episodes come in addition (the next seeds)
  # Departure 1, scene density: 16-20 obstacles per shelf instead of the paper's 25-28, so
  # that demonstrations are short enough to collect (and episodes to evaluate) on 2 cores.
  # Demonstrations, learning curve and evaluation all use this density.
  dataset_path: data/${task.name}_desk/demos.zarr
  env:
    n_obstacles: [16, 20]
data:
  batch_size: 64               # the paper's batch
training:
  # Departure 2, the training budget: a fixed step count, the same for every policy:
  # num_epochs x max_steps_per_epoch optimiser steps (an "epoch" here is one eighth of the
  # budget, so checkpoints and the learning curve fall at fixed steps).
  num_epochs: 8
  max_steps_per_epoch: 400
  lr_warmup_steps: 200
  val_max_batches: 16
  bf16: true                   # bf16 autocast (AMX); weights stay fp32
policy:
  # Departure 3, U-Net width: [128, 256, 512] instead of [512, 1024, 2048] (a quarter of the
  # width: the camera encoder, not the U-Net, dominates the step time on a CPU).
  down_dims: [128, 256, 512]
  # Departure 4, action representation: the network's target is the commanded position minus
  # the current TCP position (orientation and suction stay absolute; the policy still outputs
  # absolute TCP poses). Its normalised unit is centimetres instead of tens of centimetres,
  # so the sampler's residual error costs millimetres, which the 3000 N/m TCP stiffness turns
  # into newtons.
  action_position: relative
