"""Inputs a policy must refuse rather than repair: a float image outside [0, 1] (bytes passed as
float, which used to be clamped to 99.6 % white), NaN or infinite pixels (NaN became black),
``tcp_pose`` quaternions that are not unit (norm 0 or 2 gave finite actions), and an empty
batch (a RuntimeError deep in a convolution) — through LeRobot's ``select_action``, Diffusion
Policy's adapter and the native ``predict_action``.

*Refused cleanly*: ``SchemaError`` naming the key (and, for bytes as float, saying to divide by
255; for a quaternion, its norm and the tolerance, ``QUAT_NORM_TOLERANCE`` = 1e-3). *Data
lost*: an action came back.
"""

from __future__ import annotations

import functools

import torch

from forcediff.schema import OBS_KEYS, POSE_QUAT, SchemaError

CLASS_NAME = "policy input conventions"


@functools.lru_cache(maxsize=None)
def _setup():
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    ep = {k: torch.from_numpy(v) for k, v in synthetic_episode(8, seed=1).items()}
    p = DiffusionPolicy({"wrench": True, "tactile": True}, down_dims=[16, 32], crop_size=[64, 64],
                        num_inference_steps=2)
    p.set_normalizer(Normalizer().fit({k: v.numpy() for k, v in ep.items()}))
    return p.eval(), ep


def _refused(fn, *needles):
    def run() -> str:
        try:
            fn()
        except SchemaError as e:
            missing = [n for n in needles if n not in str(e)]
            if missing:
                raise AssertionError(f"error does not say {missing}: {e}") from e
            return "fine"
        return "lost"
    return run


def _lerobot(image=None, b=1):
    policy, ep = _setup()
    cam = ep["camera"][:b].permute(0, 3, 1, 2).float() / 255.0 if image is None else image
    policy.reset()
    return policy.select_action({"observation.images.camera": cam, "observation.state": ep["tcp_pose"][:b],
                                 "observation.wrench": ep["wrench"][:b],
                                 "observation.tactile": ep["tactile"][:b],
                                 "observation.pressure": ep["pressure"][:b, 0]})


def _image(value=None, scale=1.0):
    _, ep = _setup()
    img = ep["camera"][:1].permute(0, 3, 1, 2).float() / 255.0 * scale
    if value is not None:
        img[0, 0, 3, 3] = value
    return img


def _native(quat_scale=1.0, b=1):
    policy, ep = _setup()
    obs = {k: ep[k][None, 0:2].repeat(max(b, 1), *[1] * (ep[k].ndim))[:b].clone() for k in OBS_KEYS}
    obs["tcp_pose"][..., POSE_QUAT] *= quat_scale
    return policy.predict_action(obs)


def _adapter(quat_scale=1.0, pixel=None):
    from forcediff.adapters import DiffusionPolicyAdapter

    policy, ep = _setup()
    obs = {k: ep[k][None, 0:2].clone() for k in OBS_KEYS}
    obs["tcp_pose"][..., POSE_QUAT] *= quat_scale
    obs["camera"] = obs["camera"].permute(0, 1, 4, 2, 3).float() / 255.0
    if pixel is not None:
        obs["camera"][0, 1, 2, 5, 5] = pixel
    return DiffusionPolicyAdapter(policy).predict_action(obs)


def cases():
    nan, inf = float("nan"), float("inf")
    return [
        ("select_action float image in [0, 255]", _refused(lambda: _lerobot(_image(scale=255.0)),
                                                           "observation.images.camera", "image / 255")),
        ("select_action all-NaN image", _refused(lambda: _lerobot(torch.full((1, 3, 128, 128), nan)),
                                                 "non-finite")),
        ("select_action one inf pixel", _refused(lambda: _lerobot(_image(inf)), "non-finite")),
        ("select_action negative pixel", _refused(lambda: _lerobot(_image(-0.5)), "expected [0, 1]")),
        ("select_action batch of 0", _refused(lambda: _lerobot(b=0), "batch size 0")),
        ("adapter NaN pixel", _refused(lambda: _adapter(pixel=nan), "'camera'", "non-finite")),
        ("adapter pixel 1.5", _refused(lambda: _adapter(pixel=1.5), "'camera'", "expected [0, 1]")),
        ("adapter quaternion of norm 2", _refused(lambda: _adapter(quat_scale=2.0), "norm 2")),
        ("predict_action quaternion of norm 0", _refused(lambda: _native(0.0), "'tcp_pose'", "norm 0")),
        ("predict_action quaternion of norm 2", _refused(lambda: _native(2.0), "norm 2")),
        ("predict_action quaternion of norm 1.01", _refused(lambda: _native(1.01), "norm 1.01")),
        ("predict_action batch of 0", _refused(lambda: _native(b=0), "batch size 0")),
    ]
