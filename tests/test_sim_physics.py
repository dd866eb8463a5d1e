"""Physics calibration: free objects slide with small forces, jammed clusters push back past
F_net, ordinary pushes do not tip objects, holding still reads ~0, nothing escapes."""

import numpy as np
import pytest

from forcediff.safety import F_NET, Outcome
from forcediff.schema import make_action
from forcediff.sim.calibration import custom_scene, move_to
from forcediff.sim.objects import OBJECT_KINDS
from forcediff.sim.scene import CABINET_DEPTH, CABINET_WIDTH, cell_center

TARGET_AWAY = ("red_small_can", 0.49, -0.15)


@pytest.fixture(scope="module")
def env():
    from forcediff.sim import CabinetEnv

    e = CabinetEnv(sensor_noise=False, camera=False)
    yield e
    e.close()


@pytest.mark.parametrize("kind", ["yellow", "black", "blue", "green"])
def test_free_object_slides_under_a_small_push(env, kind):
    x, _ = cell_center(2, 2)
    env.reset(seed=0, options={"scene": custom_scene([TARGET_AWAY, (kind, x, 0.0)])})
    r = OBJECT_KINDS[kind].radius
    move_to(env, [x - r - 0.01, 0, 0.06], speed=0.1)
    trace = move_to(env, [x - r + 0.06, 0, 0.06], speed=0.02)
    push = np.array([np.linalg.norm(i["privileged"]["wrench_true"][:3]) for _, i in trace])
    sliding = push[len(push) // 2:]
    moved = np.linalg.norm(trace[-1][1]["privileged"]["xyz"][1, :2] - [x, 0.0])
    assert moved > 0.04
    # Coulomb: μ_floor m g (0.25 x 0.2–0.37 kg x 9.81 = 0.5–0.9 N)
    assert 0.3 < np.median(sliding) < 2.0 and sliding.max() < 2.5
    mu_mg = env.physics_cfg.friction_floor * OBJECT_KINDS[kind].mass * 9.81
    assert sliding.max() == pytest.approx(mu_mg, rel=0.5)


def test_jammed_cluster_reaches_actuator_limit_without_explosion():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=True, camera=False)
    objs = [("red_tea_box",) + cell_center(2, 6)]
    objs += [("yellow",) + cell_center(c, r) for r in range(6) for c in (1, 2, 3)]
    objs += [("yellow",) + cell_center(c, 6) for c in (1, 3)]
    env.reset(seed=0, options={"scene": custom_scene(objs)})
    trace = move_to(env, [0.2, 0, 0.06], speed=0.03, max_steps=200)
    f = np.array([np.linalg.norm(i["privileged"]["wrench_true"][:3]) for _, i in trace])
    assert f.max() > F_NET
    assert f.max() <= env.physics_cfg.f_max * np.sqrt(3) + 1.0  # bounded by the drive
    last = trace[-1][1]
    assert last["outcome"] == Outcome.EXCESSIVE_FORCE.value
    xyz = last["privileged"]["xyz"]
    assert np.isfinite(xyz).all() and xyz[:, 0].max() < CABINET_DEPTH
    assert last["privileged"]["tilt"].max() < 0.1
    env.close()


@pytest.mark.parametrize("kind", ["green", "yellow"])
def test_sideways_push_does_not_tip(env, kind):
    """Sweep the flank into the tallest can / a tea box by 4 cm; it slides, upright."""
    x, y = cell_center(2, 3)
    r = OBJECT_KINDS[kind].radius
    env.reset(seed=0, options={"scene": custom_scene([TARGET_AWAY, (kind, x, y)])})
    y0 = y - r - 0.0125 - 0.01
    move_to(env, [-0.05, y0, 0.06], speed=0.2)
    move_to(env, [x + 0.03, y0, 0.06], speed=0.2)
    trace = move_to(env, [x + 0.03, y0 + 0.05, 0.06], speed=0.03)
    tilt = max(i["privileged"]["tilt"][1] for _, i in trace)
    moved = trace[-1][1]["privileged"]["xyz"][1, 1] - y
    assert moved > 0.02 and tilt < np.radians(5)


def test_holding_still_out_of_contact_reads_below_1n():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=True, camera=False)
    _, info = env.reset(seed=4)
    w_meas, w_true = [], []
    for _ in range(30):
        obs, _, _, _, info = env.step(make_action([-0.12, 0.0, 0.06], 0.0, False))
        w_meas.append(obs["wrench"])
        w_true.append(info["privileged"]["wrench_true"])
    assert np.abs(np.array(w_true)[:, :3]).max() < 1e-6
    assert np.linalg.norm(np.mean(w_meas, axis=0)[:3]) < 1.0  # noise averages out
    assert np.std(np.array(w_meas)[:, 0]) == pytest.approx(env.noise_cfg.wrench_force, rel=0.4)
    env.close()


def _random_walk(env, seed, n_steps, rng):
    """Random set-point walk over the whole workspace with random suction; returns the
    number of steps run. Asserts containment and finiteness at every step."""
    from forcediff.sim.env import WORKSPACE_HIGH, WORKSPACE_LOW

    env.reset(seed=seed)
    p = np.array([-0.12, 0.0, 0.06, 0.0])
    done = 0
    for _ in range(n_steps):
        p = np.clip(p + rng.normal(0, [0.02, 0.02, 0.005, 0.08]), WORKSPACE_LOW, WORKSPACE_HIGH)
        obs, _, term, trunc, info = env.step(make_action(p[:3], p[3], rng.random() < 0.2))
        done += 1
        xyz = info["privileged"]["xyz"]
        assert np.isfinite(xyz).all() and all(np.isfinite(v).all() for v in obs.values())
        inside = xyz[:, 0] > 0.0
        assert (xyz[:, 2] > -0.005).all(), "object below the floor"
        assert (xyz[:, 0] < CABINET_DEPTH).all(), "object through the back wall"
        assert (np.abs(xyz[inside, 1]) < CABINET_WIDTH / 2).all(), "object through a side wall"
        assert (xyz[:, 2] < 0.32).all(), "object through the ceiling"
        if term or trunc:
            env.reset(seed=seed + 1000 + done)
    return done


def test_random_steps_nothing_escapes_or_goes_nan(env):
    rng = np.random.default_rng(0)
    assert _random_walk(env, 11, 300, rng) == 300


@pytest.mark.slow
def test_ten_thousand_random_steps_on_several_seeds(env):
    rng = np.random.default_rng(1)
    assert sum(_random_walk(env, s, 2500, rng) for s in range(4)) == 10_000
