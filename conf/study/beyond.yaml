# Beyond the paper, judged on the ablation study's scenes (docs/study.md, "Beyond the paper"):
#   python experiments/beyond_study.py scale=desk [KEY=VALUE ...]     (after the ablation study)
# Keys of this file are set as KEY=VALUE (checked against forcediff/study/config.py);
# train.<key>=v is passed on to train.py, eval.<key>=v to eval.py.
defaults:
  - /study_beyond_schema
  - scales                 # conf/study/scales.yaml: the values of the keys left at ??? below
  - _self_
scale: smoke               # desk | smoke | paper | test, as the study's
out: null                  # working folder; null = outputs/beyond_<scale>
study_out: null            # the ablation study's working folder (its train/<policy>/ runs); null = outputs/ablation_<scale>
results: null              # null = results/desk_beyond at scale=desk, else OUT/results
study_results: null        # the study's results (summaries.json, archive); null = results/desk at scale=desk, else study_out
only: null                 # as the study's; a row is named evaluate:<row>
stop_after: null
workers: auto
device: auto
dataset: null
first_scene: 0
n_scenes: ???              # ??? = the scale's (scales.<scale>)
max_steps: ???
n_videos: ???
envs_per_worker: ???
