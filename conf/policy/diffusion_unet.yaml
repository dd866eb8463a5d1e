# The paper's force-informed diffusion policy (forcediff/model/policy.py): camera and tactile
# ResNet-18 encoders + normalised low-dim inputs -> ConditionalUnet1D; DDPM training, DDIM
# inference. Typed by DiffusionPolicyConfig (forcediff/model/policy_config.py, registered as
# diffusion_policy_schema): an unknown key or a wrong type fails while the config is composed.
defaults:
  - diffusion_policy_schema
  - _self_

_target_: forcediff.model.policy.DiffusionPolicy
modalities: ${modalities}          # the ablation's masks (true = visible), applied in ObsEncoder
n_obs_steps: 2
horizon: 16
n_action_steps: 8
# ConditionalUnet1D
down_dims: [512, 1024, 2048]       # paper-size UNet
kernel_size: 5
n_groups: 8
step_embed_dim: 128
# camera ResNet-18 (random init + GroupNorm: no download at run time; the paper used ImageNet weights)
crop_size: [116, 116]
camera_resize: null                # or [H, W]: resize the 128x128 image (area) before the crop
camera_pool: avg
num_keypoints: 32
camera_pretrained: false           # | sim (forcediff-pretrain's file) | imagenet (BatchNorm; hub cache or a path)
camera_pretrained_path: null       # sim: default data/encoders/camera.safetensors
freeze_camera: false               # true: the camera encoder does not train; training reads its cached features
frozen_crops: 1                    # fixed camera crops of a frozen encoder (1: the centre crop)
# tactile ResNet-18 on the 20x5 tactile image
use_tactile_encoder: true
tactile_pool: avg
tactile_pretrained: false          # | sim | imagenet
tactile_pretrained_path: null      # sim: default data/encoders/tactile.safetensors
freeze_tactile: false
use_tactile_upsample: false
tactile_upsample_size: [80, 20]
lowdim_mlp: null
# diffusion process and sampler
num_train_timesteps: 100
beta_schedule: squaredcos_cap_v2
clip_sample: true
prediction_type: epsilon
scheduler: ddim
num_inference_steps: 10
ddim_eta: 0.0
inference_dtype: float32   # | bfloat16 | int8 (persistent low-precision U-Net weights in predict_action)
# action representation: absolute (the paper) | relative (position minus the current TCP position) | relative_xy (x, y relative, z absolute)
action_position: absolute
train_bf16: ${training.bf16}        # the training.bf16 switch
channels_last: true
mask_input: false                   # the network sees the applied modality mask (+ablation=dropout sets it)
# auxiliary target-localisation loss (training only; needs simulated demonstrations, see
# docs/training.md): a head on the current camera feature predicts the target's position
# relative to the TCP (privileged, from the simulator), weight x masked MSE added to the loss
aux_target:
  enabled: false
  weight: 0.1      # of the auxiliary MSE in the training loss
  standardize: true  # centre and scale each label component by the training labels' mean and std
  scale: 0.1       # m: without standardize, the label is divided by it
  hidden: 128      # hidden width of the head's MLP (not used at inference)
