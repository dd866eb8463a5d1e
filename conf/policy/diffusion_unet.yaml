# The paper's force-informed diffusion policy (forcediff/model/policy.py): camera and tactile
# ResNet-18 encoders + normalised low-dim inputs -> ConditionalUnet1D, DDPM training, DDIM inference.
# Keys mirror DiffusionPolicy's constructor one-to-one.
_target_: forcediff.model.policy.DiffusionPolicy
modalities: ${modalities}      # the ablation's masks (true = visible), read by the encoder
down_dims: [512, 1024, 2048]   # paper-size UNet
