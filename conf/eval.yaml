# Evaluation: `python eval.py checkpoint=PATH n_scenes=40 out=DIR`
#         or  `python eval.py 'checkpoints=[A.pt,B.pt,C.pt,D.pt]' n_scenes=40 out=DIR`
# Every policy runs on the same unseen scenes, seeds forcediff.task.eval_seed(first_scene ...),
# with the modality masks stored in its checkpoint, the env's impulse monitor and the 120 s timeout.
defaults:
  - _self_
  - env: null           # env=sim: conf/env/sim.yaml (then env.KEY=VALUE changes one setting)
  - guard: "off"        # guard=on: the gentleness guard (conf/guard/on.yaml; thresholds below)
  - override hydra/job_logging: forcediff   # conf/hydra/job_logging/forcediff.yaml
checkpoint: null        # one checkpoint (a .pt written by train.py) ...
checkpoints: []         # ... or several (one summary each + a combined table)
names: null             # policy names (default: from the stored modalities, e.g. wrench_tactile)
n_scenes: 40            # the paper's 40 evaluations per policy
first_scene: 0          # scene indices first_scene .. first_scene + n_scenes - 1
out: outputs/eval       # DIR: summary.json, episodes/, videos/, table.md/.csv, heatmaps.png/.pdf
workers: auto           # worker processes (auto = one per core; 1 = in this process)
envs_per_worker: 1      # episodes each worker steps in lockstep, one batched inference per chunk (docs/evaluation.md)
device: auto            # policy inference device in the workers (auto = cuda when present)
seed: 0                 # base seed of the diffusion sampling noise (+ scene seed per episode)
max_steps: null         # cut episodes after this many steps (counted as timeout); null = 120 s
n_videos: 2             # videos (external | eye-in-hand | tactile) of the first scenes per policy
latency_steps: 0        # simulated inference latency, control steps
num_inference_steps: null  # override the policy's denoising steps (null = as trained)
n_action_steps: null    # override the execution horizon: actions run per sampled chunk (null = as trained, 8)
modalities: null        # hide force modalities at evaluation time, e.g. '{wrench: true, tactile: false}' (on top of the trained mask)
mask: null              # or by name: baseline | wrench | tactile | wrench_tactile (not with modalities); a dropout policy is then named dropout:<mask>
inference_dtype: null   # override: bfloat16 (persistent bf16 U-Net weights) | int8 (int8 U-Net weights) | float32
compile: false          # torch.compile the policy's encoder + U-Net in each worker (first chunk compiles)
resume: false           # keep episodes already recorded for the same checkpoint and max_steps
guard:                  # the gentleness guard (docs/evaluation.md#gentleness-guard); null = forcediff.guard's default
  enabled: false        # set by guard=on / guard=off
  start_fraction: null  # load (fraction of the impulse limit) where it starts scaling back (0.5)
  stop_fraction: null   # load where a push into the contact is scaled to zero (0.8)
  reverse_fraction: null  # load where it backs off (0.9)
  backoff_m: null       # back-off per step, m (0.003)
  max_backoff_m: null   # most back-off before the load falls below start_fraction again, m (0.03)
  min_force_n: null     # wrench force below which the push direction is not trusted, N (3.3)
execution:              # how action chunks join (docs/evaluation.md#chunk-hand-off)
  handoff: none         # none (whole chunks) | ensemble (temporal ensembling) | blend (overlap + cross-fade)
  ensemble_every: null  # ensemble: replan every this many steps (1)
  ensemble_decay: null  # ensemble: weight exp(-m i) of the i-th oldest prediction, m (0.01)
  blend_steps: null     # blend: cross-fade length, steps (4)
progress: true
env: null               # null = the checkpoint's training task env (task.env); env=sim = conf/env/sim.yaml

hydra:
  help:
    app_name: forcediff-eval (python eval.py)
    template: |-
      Evaluate trained policies on unseen simulated scenes (the same scenes for every policy)
      and write summaries, per-episode records, videos, the outcome table and heatmaps to out=DIR.

        python eval.py checkpoint=PATH [n_scenes=40] [out=DIR] [key=value ...]  (or: forcediff-eval ...)
        python eval.py 'checkpoints=[A,B,...]' out=DIR

      PATH: a run's checkpoints/best/ (pickle-free export) or a .pt checkpoint.
      env: null (default: the checkpoint's training env) or sim (conf/env/sim.yaml), then
      env.KEY=VALUE to change one of its settings (env.sensor_noise=false).
      guard=on turns the gentleness guard on (guard.KEY=VALUE changes a threshold).
      No other config groups apply. Keys (conf/eval.yaml):

      $CONFIG
  job:
    chdir: false
  run:
    dir: ${out}
  output_subdir: .hydra
