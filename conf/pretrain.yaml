# forcediff-pretrain / python experiments/pretrain_encoders.py: the policy's camera and tactile
# ResNet-18s pre-trained on simulated frames and contacts (forcediff/pretrain/job.py), no download.
# Writes out_dir/{camera,tactile}.safetensors + .json, loaded by policy.camera_pretrained=sim /
# policy.tactile_pretrained=sim. Every stage resumes where it stopped (rerun the same command).
#   forcediff-pretrain                               # both encoders at the desk geometry
#   forcediff-pretrain encoders=[camera] camera.steps=500
#   forcediff-pretrain camera.camera_resize=null camera.crop_size=[116,116] out_dir=data/encoders_116
encoders: [camera, tactile]
out_dir: data/encoders            # not in git (tens of MB)
work_dir: ${out_dir}/work         # data chunks and the resumable training states
seed: 0
seed_offset: 100000               # training scenes: train_seed(seed_offset + i)
heldout_offset: 200000            # held-out scenes: train_seed(heldout_offset + i), never trained on
n_obstacles: [16, 20]             # the desk density (conf/scale/desk.yaml); null = the paper's 25-28
physics: {kp_lin: 1000.0, damping_lin: 87.0}   # the desk arm (pushes); null = the simulator's default
threads: 2
save_every: 100                   # training steps between resumable states
progress_bar: true
camera:
  scenes: 500                     # x poses_per_scene = 20,000 frames
  poses_per_scene: 40
  poses_from: null                # a replay buffer (demos.zarr): half the poses from its recorded TCP poses
  heldout_scenes: 25
  scenes_per_chunk: 25
  camera_resize: [64, 64]         # the policy's input geometry (policy.camera_resize, policy.crop_size)
  crop_size: [58, 58]
  random_crop: false              # centre crops: a random one shifts the view the offset labels are in
  steps: 2000
  batch_size: 64
  lr: 1.0e-3
tactile:
  scenes: 150                     # x pushes_per_scene x 8 control steps
  pushes_per_scene: 20
  heldout_scenes: 15
  scenes_per_chunk: 25
  tactile_upsample: null          # policy.use_tactile_upsample / tactile_upsample_size
  steps: 1000
  batch_size: 128
  lr: 1.0e-3
hydra:
  job:
    chdir: false
  run:
    dir: ${work_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
