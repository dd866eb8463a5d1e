# DAgger with the operator as the labeller:
#   python experiments/dagger.py scale=desk +ablation=wrench_tactile [KEY=VALUE ...]   (or forcediff-dagger)
# Keys of this file go here; every other override (scale=, +ablation=, task.*, training.*, ...)
# composes the training config (conf/config.yaml), as train.py would, for the rounds' training.
# Each round: roll out the current policy on training scenes with a beta-mixture of policy and
# operator chunks, label every visited observation history with the operator's chunk, append
# the episodes to the buffer (meta collection: dagger, round, beta), continue training from the
# current weights on the grown buffer, evaluate on eval_seed 40-49. Then a final evaluation on
# eval_seed 0-39 and the report (RESULTS/dagger.md). Every stage is resumable: rerun the same
# command after a kill.
out: null                 # working folder; null = outputs/dagger_<scale>_<ablation>
base_checkpoint: null     # the policy round 1 starts from; null = outputs/ablation_<scale>/train/<ablation>/checkpoints/best
base_buffer: null         # demonstrations copied into OUT/buffer.zarr first; null = the training config's task.dataset_path
rounds: 4
episodes_per_round: 10
beta: [0.5, 0.25, 0.125, 0.0]   # per round: probability that a chunk is the operator's (one value = every round; fewer rounds use the first values)
first_scene: 500          # rollouts use train_seed(first_scene + (round - 1) * episodes_per_round + j): training scenes the demonstrations did not use
max_steps: null           # per rollout episode; null = the task's 120 s
rollout_seed: 0           # base seed of the per-chunk draws and of the policy's sampling noise (seed= is the training's)
device: auto              # rollout inference device
rollout_workers: auto     # processes running a round's rollout episodes (one thread each; auto = one per core, 1 = in this process)
steps_per_round: 1000     # optimiser steps of each round's training (checkpointed every 50: a kill loses at most 50)
lr_warmup_steps: 20
val_fraction: 0.05        # held-out episodes of each round's training (the validation loss)
evaluate_every_round: true   # the base policy (round 0) and every round on eval_seed 40-49: the report's curve
eval_first_scene: 40      # after every round: eval_seed(40 .. 49), tuning scenes
eval_n_scenes: 10
final_evaluation: true    # after the last round: eval_seed(0 .. 39), the study's test scenes
final_first_scene: 0
final_n_scenes: 40
eval_max_steps: null      # per evaluation episode; null = the task's 120 s
workers: auto             # evaluation worker processes
envs_per_worker: 8        # evaluation episodes a worker steps in lockstep (one batched inference)
results: null             # where the final row (dagger.json) and the report (dagger.md, figures/) go; null = results/desk_beyond at scale=desk, else OUT/results
study_results: results/desk   # the study's summaries.json, whose row of the same mask the final row is compared with
progress: true
