# The paper's force ablation study in one resumable command (docs/study.md):
#   python experiments/ablation_study.py scale=desk [KEY=VALUE ...]      (or forcediff-study ...)
# Keys of this file are set as KEY=VALUE (checked against forcediff/study/config.py);
# train.<key>=v is passed on to train.py (train.training.stop_after_epoch=N ends every training
# call of this run after epoch N: a time limit for one session) and eval.<key>=v to the
# evaluation (seed, num_inference_steps, inference_dtype, compile, n_action_steps, latency_steps).
defaults:
  - /study_ablation_schema
  - scales                 # conf/study/scales.yaml: the values of the keys left at ??? below
  - _self_
scale: smoke               # desk | smoke | paper | test (conf/scale/<scale>.yaml and scales.<scale>)
out: null                  # working folder; null = outputs/ablation_<scale>
results: null              # results folder; null = results/desk at scale=desk, else the working folder
only: null                 # stages to run, comma-separated: stage or stage:name (collect, train, evaluate, influence, report)
stop_after: null           # the last stage to run
workers: auto              # evaluation worker processes (auto = one per core)
device: auto               # inference device of the evaluation and the influence analysis
dataset: null              # an existing buffer instead of collecting task.dataset_path
first_scene: 0             # the study's scenes: eval_seed(first_scene .. first_scene + n_scenes - 1)
expert: true               # evaluate the task's demonstrator as a row: `operator` (the operator), `oracle` (the scripted expert), else `expert`
oracle: ???                # also evaluate the oracle (oracle_agent: the scripted expert with the simulator's state) as the row `oracle`, an upper bound
oracle_agent:              # the oracle's settings at desk physics (those of the desk studies it demonstrated)
  _target_: forcediff.sim.expert.ScriptedExpert
  max_extract: 0
  release_sealed: true
  home_dwell_s: 1.6
earlier_results: ???       # an earlier study's results folder (relative to the checkout) put beside this one in the report; null = none
demos: null                # a data-scaling point: baseline and wrench_tactile trained on this many demonstrations (own buffer and folders, no reference rows, curve or shipping; docs/study.md)
scaling: ???               # the data-scaling points (demos=N runs) whose rows this study's report shows beside its own
curve_first_scene: 40      # the learning curve's scenes: eval_seed 40-49 (tuning scenes, never the study's)
curve_n_scenes: 10
curve_points: 4            # the learning curve: after each quarter of the budget
n_scenes: ???              # ??? = the scale's (scales.<scale>)
max_steps: ???             # per episode; null = the task's 120 s
n_videos: ???              # videos of the first scenes per policy
influence_windows: ???     # observation windows of the modality-influence analysis
curve: ???                 # the learning curve of wrench_tactile
ship: ???                  # export wrench_tactile as int8 to RESULTS/wrench_tactile/ and evaluate that export
envs_per_worker: ???       # episodes each evaluation worker steps in lockstep (one batched inference)
