# Training configuration: `python train.py +ablation=NAME [scale=paper|smoke|test] [key=value ...]`
# Checked against the structured schema forcediff/workspace/config.py (train_schema): a mistyped
# key or a wrong type fails at start-up naming the key.
defaults:
  - train_schema
  - _self_
  - task: sim_cabinet
  - policy: diffusion_unet
  - scale: paper
  - override hydra/job_logging: forcediff   # conf/hydra/job_logging/forcediff.yaml
  # - ablation: (not here: pick exactly one with +ablation=baseline|wrench|tactile|wrench_tactile)

modalities: ???        # set by +ablation=...; true = the policy sees it (hidden = zero-masked)
seed: 0
resume: false          # continue <run_dir>/checkpoints/latest.pt exactly (model, EMA, optimiser, LR, RNG, epoch)
run_dir: null          # null = Hydra's run directory below; give an existing one with resume=true

data:
  batch_size: 64
  val_fraction: 0.1    # held-out episodes for the validation loss
  split_seed: 0
  in_memory: true

training:              # Diffusion Policy's image-UNet defaults, the same for all four ablations
  num_epochs: 200
  lr: 1.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
  lr_scheduler: cosine
  lr_warmup_steps: 500
  grad_clip_norm: null
  fused_optimizer: true   # one fused AdamW kernel per step (same update, ~5x less optimiser time on CPU)
  bf16: false          # bf16 autocast (CPU with AMX or GPU); weights stay fp32
  compile: false       # torch.compile encoder + U-Net (first step compiles; checkpoints unchanged)
  device: auto         # auto = CUDA when present, else CPU
  num_threads: null    # CPU threads (null = one per core; 1 on a machine shared with other busy jobs)
  max_steps_per_epoch: null
  val_every: 1
  val_max_batches: null
  checkpoint_every: 1
  stop_after_epoch: null   # end this process after N epochs (time-limited jobs); resume=true continues
  ema: {enabled: true, power: 0.75, max_value: 0.9999, min_value: 0.0, inv_gamma: 1.0, update_after_step: 0}
  init_from: null      # start a new run from these weights (.pt or export folder; EMA weights + normaliser); null = seeded init
  eval_every: null     # closed-loop rollouts of the (EMA) policy every N epochs (and after the last); null = off
  eval_scenes:         # held-out scenes eval_seed(first_scene ..); results in <run_dir>/eval_during_training.csv
    first_scene: 0
    n_scenes: 10
    max_steps: null    # per episode; null = the task's 120 s
    video: true        # one mp4 (first scene) per evaluation, also logged to wandb as eval/video

logging:
  mode: disabled       # disabled | offline | online (wandb; only `online` needs an account)
  project: forcediff
  entity: null
  group: null
  name: null
  tags: []
  progress_bar: true

distributed:           # used under torchrun (WORLD_SIZE > 1)
  backend: auto        # nccl on CUDA, gloo on CPU
  timeout_s: 7200      # ranks wait at a barrier while rank 0 collects the dataset
  find_unused_parameters: false

hydra:
  help:
    app_name: forcediff-train (python train.py)
    template: |-
      Train a force-informed diffusion policy on a replay buffer of demonstrations
      (the simulator's is collected with the scripted expert on first use).

        python train.py +ablation=NAME [scale=S] [task=T] [key=value ...]    (or: forcediff-train ...)

      Config groups (group=option):
        +ablation   required: baseline | wrench | tactile | wrench_tactile (the force modalities seen)
                    | dropout (one policy seeing both, trained with each hidden at random)
        scale       paper (default, GPU) | desk (2-core CPU, hours) | smoke (CPU, minutes) | test
        task        sim_cabinet (default) | real_cabinet (a recorded dataset, task.dataset_path=...)
        policy      diffusion_unet

      Common keys: seed, run_dir, resume=true, task.dataset_path, task.n_demos (0 = every
      episode of the buffer), data.batch_size, training.num_epochs, training.device,
      training.eval_every, logging.mode. Multirun: -m +ablation=baseline,wrench seed=0,1.
      The full composed config: python train.py +ablation=wrench_tactile --cfg job

      After a single run the command that evaluates it is printed, and (without run_dir=)
      outputs/train/latest points at its folder: checkpoints/latest.pt resumes,
      checkpoints/best/ is the lowest-validation-loss policy to evaluate.
  job:
    chdir: false       # paths stay relative to where train.py was started
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task.name}_${oc.select:hydra.runtime.choices.ablation,none}_${scale_name}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${oc.select:hydra.runtime.choices.ablation,none}_seed${seed}
  callbacks:
    ensure_dataset:    # collect the (sim) dataset once before a multirun's jobs
      _target_: forcediff.workspace.train.EnsureDatasetCallback
    sweep_summary:     # a multirun ends by printing its sweep folder
      _target_: forcediff.cli.train.SweepSummaryCallback
