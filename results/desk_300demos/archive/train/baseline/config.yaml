task:
  name: sim_cabinet
  source: sim
  dataset_path: data/sim_cabinet_desk_operator_300demos/demos.zarr
  n_demos: 300
  n_val_demos: 10
  collect_workers: 2
  collect_max_attempts: null
  only_successful: true
  env:
    _target_: forcediff.sim.env.CabinetEnv
    sensor_noise: true
    n_obstacles:
    - 16
    - 20
    physics:
      kp_lin: 1000.0
      damping_lin: 87.0
  agent:
    _target_: forcediff.operator.agent.OperatorAgent
    home_dwell_s: 1.6
    home_lift_m: 0.015
    home_settle_m: 0.01
    push_lead_m: 0.02
    sweep_lead_m: 0.02
    sweep_fwd_m: 0.008
  collect_perturbation:
    p_chunk: 0.0
    sigma: 0.008
    max_offset: 0.016
    p_overshoot: 0.5
    overshoot_min: 0.05
    overshoot_max: 0.1
policy:
  modalities:
    wrench: false
    tactile: false
  n_obs_steps: 2
  horizon: 16
  n_action_steps: 8
  down_dims:
  - 128
  - 256
  - 512
  kernel_size: 5
  n_groups: 8
  step_embed_dim: 128
  crop_size:
  - 58
  - 58
  camera_resize:
  - 64
  - 64
  camera_pool: avg
  num_keypoints: 32
  camera_pretrained: sim
  camera_pretrained_path: null
  freeze_camera: true
  frozen_crops: 1
  use_tactile_encoder: true
  tactile_pool: avg
  tactile_pretrained: sim
  tactile_pretrained_path: null
  freeze_tactile: true
  use_tactile_upsample: false
  tactile_upsample_size:
  - 80
  - 20
  lowdim_mlp: null
  num_train_timesteps: 100
  beta_schedule: squaredcos_cap_v2
  clip_sample: true
  prediction_type: sample
  scheduler: ddim
  num_inference_steps: 10
  ddim_eta: 0.0
  inference_dtype: float32
  action_position: relative_xy
  train_bf16: false
  channels_last: true
  mask_input: false
  aux_target:
    enabled: true
    weight: 0.1
    standardize: true
    scale: 0.1
    hidden: 128
  camera_init:
    kind: sim
    path: data/encoders/camera.safetensors
    digest: sha256:ae82c8f26a15956a0d9700d0468ff0377329bf7f66566b7cfb0e98af862ee983
  tactile_init:
    kind: sim
    path: data/encoders/tactile.safetensors
    digest: sha256:849a44ed4241106bc900a7409478fd93e75fee1129d91e2b11e32020705ccfd6
  _target_: forcediff.model.policy.DiffusionPolicy
modalities:
  wrench: false
  tactile: false
scale_name: desk
data:
  batch_size: 64
  val_fraction: 0.1
  split_seed: 0
  in_memory: true
  pad_after: 14
training:
  num_epochs: 12
  lr: 0.0001
  betas:
  - 0.95
  - 0.999
  weight_decay: 1.0e-06
  lr_scheduler: cosine
  lr_warmup_steps: 100
  grad_clip_norm: null
  fused_optimizer: true
  bf16: false
  compile: false
  device: auto
  num_threads: null
  max_steps_per_epoch: 500
  val_every: 1
  val_max_batches: 16
  checkpoint_every: 1
  stop_after_epoch: null
  ema:
    enabled: true
    power: 0.75
    max_value: 0.9999
    min_value: 0.0
    inv_gamma: 1.0
    update_after_step: 0
  eval_every: null
  eval_scenes:
    first_scene: 0
    n_scenes: 10
    max_steps: null
    video: true
  modality_dropout:
    wrench: 0.0
    tactile: 0.0
  init_from: null
logging:
  mode: disabled
  project: forcediff
  entity: null
  group: null
  name: null
  tags: []
  progress_bar: true
distributed:
  backend: auto
  timeout_s: 7200
  find_unused_parameters: false
seed: 0
resume: false
run_dir: /work/main/outputs/ablation_desk_300demos/train/baseline
