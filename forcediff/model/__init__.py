"""Policy model: ResNet-18 encoders with modality masks, ConditionalUnet1D, DDPM/DDIM, EMA, policy."""

from forcediff.model.ema import EMAModel
from forcediff.model.obs_encoder import ObsEncoder
from forcediff.model.policy import PRESETS, DiffusionPolicy, make_policy
from forcediff.model.policy_config import DiffusionPolicyConfig
from forcediff.model.schedulers import DDIMScheduler, DDPMScheduler
from forcediff.model.unet import ConditionalUnet1D

__all__ = ["ConditionalUnet1D", "DDIMScheduler", "DDPMScheduler", "DiffusionPolicy", "DiffusionPolicyConfig",
           "EMAModel", "ObsEncoder", "PRESETS", "make_policy"]
