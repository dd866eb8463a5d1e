"""Observations a trained policy must never turn into actions: NaN, infinite or impossible
values (beyond ``forcediff.schema.VALUE_RANGES``) in a visible input — wrench, tactile,
``tcp_pose``, pressure — and anything at all in a hidden (masked) modality.

*Refused cleanly*: ``predict_action`` raises ``SchemaError`` naming the visible key (it used
to return NaN actions); for a hidden modality it returns exactly the actions it returns for a
zero input, because hidden inputs are replaced, never multiplied by zero (0 x NaN is NaN).
*Data lost*: NaN or silently different actions.
"""

from __future__ import annotations

import functools

import torch

from forcediff.schema import OBS_KEYS, SchemaError

CLASS_NAME = "policy inputs"


@functools.lru_cache(maxsize=None)
def _policies():
    """A tiny policy per modality set, all with the same weights, and one observation batch."""
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    ep = synthetic_episode(32, seed=0)
    norm = Normalizer().fit(ep)
    out = {}
    for name, mods in {"wrench_tactile": (True, True), "baseline": (False, False)}.items():
        p = DiffusionPolicy({"wrench": mods[0], "tactile": mods[1]}, down_dims=[16, 32], crop_size=[64, 64])
        p.set_normalizer(norm)
        if out:
            p.load_state_dict(next(iter(out.values())).state_dict())
        out[name] = p.eval()
    obs = {k: torch.from_numpy(ep[k][None, 0:2]).clone() for k in OBS_KEYS}
    return out, obs


def _act(policy, obs):
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(0))


def _visible(key, index, value):
    def run() -> str:
        policies, obs = _policies()
        bad = {**obs, key: obs[key].clone()}
        bad[key][index] = value
        try:
            a = _act(policies["wrench_tactile"], bad)
        except SchemaError as e:
            if f"'{key}'" not in str(e):
                raise AssertionError(f"error does not name {key}: {e}") from e
            return "fine"
        assert a is not None
        return "lost"  # an action (NaN or not) came out of an impossible input
    return run


def _hidden(value):
    def run() -> str:
        policies, obs = _policies()
        want = _act(policies["baseline"], obs)
        junk = {**obs, **{k: torch.full_like(obs[k], value) for k in ("wrench", "tactile")}}
        got = _act(policies["baseline"], junk)
        return "fine" if torch.equal(got, want) else "lost"
    return run


def cases():
    nan, inf = float("nan"), float("inf")
    return [
        ("NaN visible wrench", _visible("wrench", (0, 1, 0), nan)),
        ("1e6 N visible wrench", _visible("wrench", (0, 1, 1), 1e6)),
        ("-inf visible wrench torque", _visible("wrench", (0, 0, 5), -inf)),
        ("NaN tcp_pose position", _visible("tcp_pose", (0, 1, 0), nan)),
        ("NaN tcp_pose quaternion", _visible("tcp_pose", (0, 0, 4), nan)),
        ("tcp_pose 50 m away", _visible("tcp_pose", (0, 1, 2), 50.0)),
        ("inf pressure", _visible("pressure", (0, 1, 0), inf)),
        ("NaN visible taxel", _visible("tactile", (0, 1, 1, 7, 2), nan)),
        ("100 N visible taxel", _visible("tactile", (0, 0, 0, 0, 0), 100.0)),
        ("NaN hidden wrench + tactile", _hidden(nan)),
        ("inf hidden wrench + tactile", _hidden(inf)),
        ("1e30 hidden wrench + tactile", _hidden(1e30)),
    ]
