# The evaluation side of each training scale (conf/scale/<name>.yaml sets the demos and the
# training budget). A study key left at ??? in ablation.yaml / beyond.yaml takes its value here.
scales:
  desk:   {n_scenes: 40, max_steps: null, n_videos: 2, influence_windows: 64, curve: true, ship: true, envs_per_worker: 8,
          oracle: true, earlier_results: results/desk_first, scaling: [300]}
  smoke:  {n_scenes: 2, max_steps: null, n_videos: 1, influence_windows: 8, curve: false, ship: false, envs_per_worker: 1}
  paper:  {n_scenes: 40, max_steps: null, n_videos: 3, influence_windows: 256, curve: true, ship: false, envs_per_worker: 1}
  test:   {n_scenes: 1, max_steps: 10, n_videos: 0, influence_windows: 4, curve: false, ship: false, envs_per_worker: 1}
