"""DiffusionPolicyConfig: every setting of :class:`~forcediff.model.policy.DiffusionPolicy`, typed.

One dataclass is the policy's configuration everywhere:

- Hydra's schema of the ``policy`` config group (registered by
  :func:`forcediff.workspace.config.register_configs`; ``conf/policy/diffusion_unet.yaml``
  extends it), so a mistyped key (``policy.horizn=16``) or a wrong type (``policy.horizon=abc``)
  fails while the config is composed, naming the key, and an impossible value (``n_action_steps``
  > ``horizon - n_obs_steps + 1``) fails in :meth:`DiffusionPolicyConfig.__post_init__` before any
  data is touched;
- what the policy is built from (``DiffusionPolicy(config)``) and keeps as ``policy.config``;
- what a checkpoint's policy block and an export's ``config.json`` ``policy`` entry hold
  (``dataclasses.asdict``), and what :meth:`DiffusionPolicyConfig.from_dict` reads back: keys
  an earlier forcediff did not write take their defaults, unknown keys and mistyped values are
  one error naming the key.
"""

from __future__ import annotations

import dataclasses
import difflib
import numbers
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Union

from forcediff.modalities import check_modalities
from forcediff.model.policy_checks import check_sampling_values
from forcediff.schema import HORIZON, N_ACTION_STEPS, N_OBS_STEPS

POLICY_TARGET = "forcediff.model.policy.DiffusionPolicy"
"""The ``_target_`` of the policy block: the registered class a stored config builds."""
ACTION_POSITIONS: tuple[str, ...] = ("absolute", "relative", "relative_xy")
"""How the network's target holds the commanded TCP position: ``absolute`` (the paper: the
cabinet-frame position), ``relative`` (minus the current measured TCP position, i.e. the
position part of ``tcp_pose`` at the last observation step; added back in ``predict_action``)
or ``relative_xy`` (x and y relative, the height absolute: a height that is nearly always
constant keeps its anchor instead of adding each chunk's error to the last). Orientation and
gripper stay absolute either way; ``predict_action`` returns absolute poses."""
INFERENCE_DTYPE_NAMES: tuple[str, ...] = ("float32", "bfloat16", "int8")
"""``inference_dtype`` values: fp32, persistent bf16 or int8 U-Net weights in ``predict_action``."""


class PolicyConfigError(ValueError):
    """A policy setting is unknown, mistyped or impossible; the message names ``policy.<key>``."""


@dataclass
class AuxTargetConfig:
    """The auxiliary target-localisation loss (training only; off by default): an MLP head on
    the camera feature of the current observation step predicts the target's (x, y) relative to
    the TCP (``batch["aux_target"]``, m), and ``weight`` x its masked MSE joins the diffusion
    loss. The head is built only when enabled and is never used by ``predict_action``."""

    enabled: bool = False
    weight: float = 0.1
    """Of the auxiliary MSE in the training loss (>= 0)."""
    standardize: bool = True
    """Centre and scale each label component by the training labels' mean and standard
    deviation (:meth:`DiffusionPolicy.set_aux_label_stats`) instead of dividing by ``scale``."""
    scale: float = 0.1
    """m: without ``standardize`` the label is divided by it, so 0.1 m -> 1 (> 0)."""
    hidden: int = 128
    """Hidden width of the head's MLP (>= 1)."""

    def __post_init__(self):
        _check_fields(self, "policy.aux_target")
        if self.weight < 0 or self.scale <= 0 or self.hidden < 1:
            raise PolicyConfigError(f"policy.aux_target: need weight >= 0, scale > 0 and hidden >= 1, got "
                                    f"{dataclasses.asdict(self)}")


@dataclass
class DiffusionPolicyConfig:
    """The policy's settings (conf/policy/diffusion_unet.yaml lists them with comments).

    ``modalities`` is ``{"wrench": bool, "tactile": bool}``, true = visible (set by
    ``+ablation=NAME``). Shapes: ``n_obs_steps`` observation frames condition a ``horizon``-step
    action sequence, of which ``n_action_steps`` (≤ horizon − n_obs_steps + 1) are executed.
    """

    modalities: Dict[str, bool]
    n_obs_steps: int = N_OBS_STEPS
    horizon: int = HORIZON
    n_action_steps: int = N_ACTION_STEPS
    # ConditionalUnet1D
    down_dims: List[int] = field(default_factory=lambda: [512, 1024, 2048])
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    # camera ResNet-18
    crop_size: List[int] = field(default_factory=lambda: [116, 116])
    """[H, W] camera crop (random in training, centred at inference; of the resized image with
    ``camera_resize``)."""
    camera_resize: Optional[List[int]] = None
    """[H, W] the 128 x 128 camera image is resized to (area averaging) before the crop, or null."""
    camera_pool: str = "avg"
    num_keypoints: int = 32
    """Keypoints of ``spatial_softmax`` pooling."""
    camera_pretrained: Union[bool, str] = False
    """false (random, GroupNorm) | ``sim`` (forcediff-pretrain's file) | ``imagenet`` / true."""
    camera_pretrained_path: Optional[str] = None
    freeze_camera: bool = False
    """The camera encoder does not train; training may read its cached features."""
    frozen_crops: int = 1
    """Fixed camera crops of a frozen encoder (1: the centre crop)."""
    # tactile ResNet-18 on the 20 x 5 tactile image
    use_tactile_encoder: bool = True
    tactile_pool: str = "avg"
    tactile_pretrained: Union[bool, str] = False
    tactile_pretrained_path: Optional[str] = None
    freeze_tactile: bool = False
    use_tactile_upsample: bool = False
    """Upsample the tactile image (nearest) to ``tactile_upsample_size`` first."""
    tactile_upsample_size: List[int] = field(default_factory=lambda: [80, 20])
    lowdim_mlp: Optional[List[int]] = None
    """Hidden sizes of an MLP on the 14-d low-dim vector (null: concatenated as is)."""
    # diffusion process and sampler
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "epsilon"
    scheduler: str = "ddim"
    """Sampler of ``predict_action``: ``ddim`` or ``ddpm``."""
    num_inference_steps: int = 10
    ddim_eta: float = 0.0
    """DDIM stochasticity in [0, 1] (0 = deterministic)."""
    inference_dtype: str = "float32"
    """One of :data:`INFERENCE_DTYPE_NAMES`."""
    action_position: str = "absolute"
    """One of :data:`ACTION_POSITIONS` (the normaliser is fitted on the targets it makes)."""
    train_bf16: bool = False
    """bf16 autocast for the networks of ``compute_loss`` (the loss in fp32)."""
    channels_last: bool = True
    mask_input: bool = False
    """The network sees the applied modality mask (the modality-dropout policy)."""
    aux_target: Optional[AuxTargetConfig] = None
    """The auxiliary loss's settings; null = off (a mapping fills the missing keys from
    :class:`AuxTargetConfig`'s defaults)."""
    camera_init: Optional[Dict[str, Any]] = None
    """Set by the policy: the record (``{"kind", "path", "digest"}``) of the pretrained weights
    the camera encoder started from, or null (random). A config with it reads no weight file:
    the weights come from the state dict loaded next (how checkpoints and exports rebuild)."""
    tactile_init: Optional[Dict[str, Any]] = None
    """The same record for the tactile encoder."""
    _target_: str = POLICY_TARGET
    """The registered class this config builds (a stored config names it)."""

    def __post_init__(self):
        if dataclasses.is_dataclass(self.modalities):   # a typed config's ``${modalities}`` node
            self.modalities = dataclasses.asdict(self.modalities)
        self.modalities = check_modalities(self.modalities)
        if isinstance(self.aux_target, Mapping):
            self.aux_target = _aux_from(self.aux_target)
        _check_fields(self, "policy")
        self._check_values()

    def _check_values(self) -> None:
        """The impossible combinations, each named (ValueError: PolicyConfigError)."""
        if self.n_obs_steps < 1 or self.horizon < 1 or self.n_action_steps < 1:
            raise PolicyConfigError("policy: n_obs_steps, horizon and n_action_steps must be >= 1, got "
                                    f"{self.n_obs_steps}, {self.horizon}, {self.n_action_steps}")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise PolicyConfigError(f"policy.n_action_steps={self.n_action_steps} must be <= horizon - "
                                    f"n_obs_steps + 1 = {self.horizon - self.n_obs_steps + 1}")
        multiple = 2 ** (len(self.down_dims) - 1)
        if self.horizon % multiple:
            raise PolicyConfigError(f"policy.horizon={self.horizon} must be a multiple of {multiple} for "
                                    f"down_dims={self.down_dims}")
        for key, allowed in (("action_position", ACTION_POSITIONS),
                             ("inference_dtype", INFERENCE_DTYPE_NAMES)):
            if getattr(self, key) not in allowed:
                raise PolicyConfigError(f"policy.{key} must be one of {list(allowed)}, "
                                        f"got {getattr(self, key)!r}")
        try:
            check_sampling_values(self.num_train_timesteps, self.num_inference_steps, self.ddim_eta)
        except ValueError as e:
            raise PolicyConfigError(str(e)) from None

    @classmethod
    def from_dict(cls, block: Mapping[str, Any]) -> "DiffusionPolicyConfig":
        """The config of a stored policy block (``_target_`` and the fields, plain values);
        fields the block lacks take their defaults (a file of an earlier forcediff).

        Raises:
            PolicyConfigError: an unknown key (with the nearest known one), a missing
            ``modalities``, a mistyped or impossible value, naming ``policy.<key>``.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(block) - set(names))
        if unknown:
            near = difflib.get_close_matches(unknown[0], names, n=1)
            hint = f"did you mean {near[0]!r}?" if near else f"the keys are {names}"
            raise PolicyConfigError(f"policy: unknown key {unknown[0]!r} ({hint})")
        if "modalities" not in block:
            raise PolicyConfigError("policy.modalities: missing ({'wrench': bool, 'tactile': bool})")
        return cls(**dict(block))


def _aux_from(block: Mapping[str, Any]) -> AuxTargetConfig:
    """``aux_target`` given as a mapping (missing keys from the defaults)."""
    block = dict(block)
    names = [f.name for f in dataclasses.fields(AuxTargetConfig)]
    unknown = sorted(set(block) - set(names))
    if unknown:
        raise PolicyConfigError(f"policy.aux_target: unknown key(s) {unknown}; known: {sorted(names)}")
    return AuxTargetConfig(**block)


def _check_fields(obj, prefix: str) -> None:
    """Check every field of the dataclass ``obj`` against its annotation and store it normalised
    (tuples as lists, ints of float fields as floats), naming ``prefix.<field>`` on a mismatch."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        key = f"{prefix}.{f.name}"
        setattr(obj, f.name, _checked(getattr(obj, f.name), hints[f.name], key))


def _checked(value: Any, hint: Any, key: str) -> Any:
    """``value`` if it fits the type ``hint`` (normalised), else PolicyConfigError naming ``key``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or (isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, hint)):
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _checked(value, arg, key)
            except PolicyConfigError:
                continue
    elif origin in (list, List) and isinstance(value, (list, tuple)):
        return [_checked(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
    elif origin in (dict, Dict) and isinstance(value, Mapping) and all(isinstance(k, str) for k in value):
        return {k: _checked(v, args[1], f"{key}.{k}") for k, v in value.items()}
    elif hint is bool and isinstance(value, bool):
        return value
    elif hint is int and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    elif hint is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    elif hint is str and isinstance(value, str):
        return value
    raise PolicyConfigError(f"{key}: expected {_type_name(hint)}, got {value!r}")


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")
