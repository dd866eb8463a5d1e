"""The gentleness guard: never more push along the measured force direction, the identity below
its start fraction, hand-computed outputs, and a scripted push into a cabinet wall in the real
MuJoCo env that ends in excessive force without the guard and not with it."""

import math

import numpy as np
import pytest

from forcediff.guard import (
    GUARD_BACKOFF_M,
    GUARD_MAX_BACKOFF_M,
    GentlenessGuard,
    GuardConfig,
    load_fraction,
    push_direction,
    rotate,
)
from forcediff.safety import I_NET_LIMIT, I_PEAK_LIMIT, WARNING_FRACTION, ImpulseStatus, Outcome
from forcediff.schema import make_action, yaw_to_quat

P = np.array([0.2, 0.1, 0.06])
YAW90 = yaw_to_quat(math.pi / 2)   # TCP x axis along cabinet +y


def status(r_net=0.0, r_peak=0.0) -> ImpulseStatus:
    """An ImpulseStatus at load fractions r_net, r_peak of the impulse limits."""
    i_net, i_peak = r_net * I_NET_LIMIT, r_peak * I_PEAK_LIMIT
    return ImpulseStatus(i_net / 0.8, i_peak / 0.8, i_net, i_peak, False, None, False, 0.0, 0.0)


def obs(wrench_force, quat=YAW90, pos=P):
    w = np.zeros(6, np.float32)
    w[:3] = wrench_force
    return {"wrench": w, "tcp_pose": np.r_[pos, quat].astype(np.float32)}


def act(pos, yaw=math.pi / 2, suction=True):
    return make_action(pos, yaw, suction)


def test_defaults_are_fractions_of_the_one_limit_definition():
    cfg = GuardConfig()
    assert cfg.stop_fraction == WARNING_FRACTION
    assert 0 < cfg.start_fraction < cfg.stop_fraction < cfg.reverse_fraction < 1
    assert load_fraction(status(0.3, 0.7)) == pytest.approx(0.7)
    assert load_fraction(status(0.9, 0.2)) == pytest.approx(0.9)


def test_push_direction_is_minus_the_wrench_force_in_the_cabinet_frame():
    # the tip (TCP x, = cabinet +y at yaw 90 deg) pushes into a wall: the wall pushes back, F_x < 0
    d, f = push_direction(obs([-10.0, 0.0, 0.0]))
    np.testing.assert_allclose(d, [0.0, 1.0, 0.0], atol=1e-7)
    assert f == pytest.approx(10.0)
    # TCP y (left) = cabinet -x at yaw 90 deg: a reading of +F_y means pushing towards +x
    d, _ = push_direction(obs([0.0, 5.0, 0.0]))
    np.testing.assert_allclose(d, [1.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(rotate([0, 0, 0, 1], [1.0, 2.0, 3.0]), [1.0, 2.0, 3.0])


@pytest.mark.parametrize("r, expected_y", [
    (0.49, 0.12),    # below start: unchanged
    (0.65, 0.11),    # halfway between start 0.5 and stop 0.8: half of the 2 cm push
    (0.85, 0.10),    # beyond stop: no push into the contact
    (0.95, 0.10 - GUARD_BACKOFF_M),   # beyond reverse: back off 3 mm
])
def test_hand_computed_scaling_and_back_off(r, expected_y):
    g = GentlenessGuard(GuardConfig(enabled=True))
    a = act([0.21, 0.12, 0.07])          # 1 cm along x, 2 cm into the wall (+y), 1 cm up
    out = g.filter(a, obs([-20.0, 0.0, 0.0]), {"impulse": status(r_peak=r)})
    np.testing.assert_allclose(out[:3], [0.21, expected_y, 0.07], atol=1e-7)
    np.testing.assert_array_equal(out[3:], a[3:])   # orientation and suction unchanged
    assert out.dtype == np.float32


def test_retreat_already_commanded_is_kept_and_back_off_is_bounded():
    g = GentlenessGuard(GuardConfig(enabled=True))
    away = act([0.2, 0.09, 0.06])   # the policy already retreats 1 cm
    assert g.filter(away, obs([-20.0, 0, 0]), {"impulse": status(0.7)}) is away
    push, o, info = act([0.2, 0.13, 0.06]), obs([-20.0, 0, 0]), {"impulse": status(0.97)}
    n = round(GUARD_MAX_BACKOFF_M / GUARD_BACKOFF_M)
    for _ in range(n):
        assert g.filter(push, o, info)[1] == pytest.approx(0.1 - GUARD_BACKOFF_M)
    assert g.backed_off_m == pytest.approx(GUARD_MAX_BACKOFF_M) and g.reverse_steps == n
    assert g.filter(push, o, info)[1] == pytest.approx(0.1)     # budget spent: hold
    g.filter(push, o, {"impulse": status(0.3)})                 # load below start: budget back
    assert g.filter(push, o, info)[1] == pytest.approx(0.1 - GUARD_BACKOFF_M)


def test_identity_below_start_fraction_and_without_a_trusted_direction():
    rng = np.random.default_rng(1)
    g = GentlenessGuard(GuardConfig(enabled=True))
    for _ in range(200):
        a = act(rng.uniform(-0.2, 0.5, 3))
        o = obs(rng.normal(0, 30, 3), quat=yaw_to_quat(rng.uniform(-1, 1)))
        r = rng.uniform(0, g.cfg.start_fraction - 1e-6, 2)
        assert g.filter(a, o, {"impulse": status(*r)}) is a
    weak = obs([-3.0, 0.0, 0.0])   # below the 3.3 N wrench noise floor
    a = act([0.2, 0.15, 0.06])
    assert g.filter(a, weak, {"impulse": status(0.99)}) is a
    assert g.active_steps == 0
    with pytest.raises(ValueError, match="impulse"):
        g.filter(a, weak, {})


def test_property_never_more_displacement_along_the_push_direction():
    """Seeded random wrenches, orientations (any unit quaternion), commands, loads and guard
    states: the commanded displacement along d never grows and only its d component changes."""
    rng = np.random.default_rng(0)
    g = GentlenessGuard(GuardConfig(enabled=True))
    changed = 0
    for _ in range(1000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.uniform([-0.2, -0.19, 0.03], [0.5, 0.19, 0.24])
        o = obs(rng.normal(0, 25, 3), quat=q, pos=p)
        a = np.r_[p + rng.normal(0, 0.02, 3), q, rng.integers(0, 2)].astype(np.float32)
        g.backed_off_m = rng.uniform(0, GUARD_MAX_BACKOFF_M * 1.2)
        out = g.filter(a, o, {"impulse": status(*rng.uniform(0, 1.1, 2))})
        d, _ = push_direction(o)
        p32 = o["tcp_pose"][:3].astype(np.float64)
        before = np.dot(a[:3] - p32, d)
        after = np.dot(out[:3].astype(np.float64) - p32, d)
        assert after <= before + 1e-6
        delta = out[:3].astype(np.float64) - a[:3]
        np.testing.assert_allclose(delta - np.dot(delta, d) * d, 0.0, atol=1e-6)   # perpendicular kept
        np.testing.assert_array_equal(out[3:], a[3:])
        changed += not np.array_equal(out, a)
    assert changed > 200   # the property was exercised, not only the identity


def test_config_from_a_block_and_its_checks():
    cfg = GuardConfig.from_mapping({"enabled": True, "start_fraction": 0.4, "backoff_m": None})
    assert cfg.enabled and cfg.start_fraction == 0.4 and cfg.backoff_m == GUARD_BACKOFF_M
    with pytest.raises(ValueError, match="fractions"):
        GuardConfig(start_fraction=0.9, stop_fraction=0.8)
    with pytest.raises(ValueError, match="unknown guard"):
        GuardConfig.from_mapping({"enable": True})


class WallPusher:
    """Scripted agent: into the cabinet to x = 0.23 m, then sideways into the left wall (y = +0.19 m
    and beyond, clipped by the env to the wall plane) at 2 cm per step."""

    name, version, n_obs_steps = "wall_pusher", "1", 1

    def reset(self, seed):
        self.k = 0

    def act(self, obs_history, info):
        self.k += 1
        pos = [min(-0.12 + 0.025 * self.k, 0.23), 0.02 * max(0, self.k - 14), 0.06]
        return make_action(pos, 0.0, False)[None]


def test_scripted_push_into_a_wall_is_excessive_force_without_the_guard_and_not_with_it():
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv
    from forcediff.sim.calibration import custom_scene

    env = CabinetEnv(sensor_noise=True, camera=False)
    scene = custom_scene([("red_small_can", 0.45, -0.12)])
    env.reset(seed=0, options={"scene": scene})

    class SceneEnv:   # the same custom scene at every reset
        source = "sim"

        def reset(self, seed=None):
            return env.reset(seed=seed, options={"scene": scene})

        def step(self, action):
            return env.step(action)

    plain = run_episode(SceneEnv(), WallPusher(), seed=0, record=False, max_steps=55)
    guarded = run_episode(SceneEnv(), WallPusher(), seed=0, record=False, max_steps=55,
                          guard=GuardConfig(enabled=True))
    env.close()
    assert plain.outcome == Outcome.EXCESSIVE_FORCE and plain.n_steps < 40
    assert guarded.outcome == Outcome.TIMEOUT and guarded.n_steps == 55
    assert max(guarded.traces["i_net"].max() / I_NET_LIMIT, guarded.traces["i_peak"].max() / I_PEAK_LIMIT) < 1
    assert guarded.execution["guard_active_steps"] > 0 and guarded.execution["guard_reverse_steps"] > 0
    assert "guard_active_steps" not in plain.execution
