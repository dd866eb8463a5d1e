"""Suction: seals only when touching and aligned, holds up to the pull limit, release drops,
pressure semantics (atmospheric off, below −6.9 kPa only when sealed); the success test."""

import numpy as np
import pytest

from forcediff.safety import Outcome
from forcediff.schema import GRASP_PRESSURE_KPA, make_action
from forcediff.sim.calibration import custom_scene, move_to
from forcediff.sim.objects import OBJECT_KINDS
from forcediff.sim.scene import cell_center
from forcediff.sim.suction import SuctionConfig


def _env(**kw):
    from forcediff.sim import CabinetEnv

    return CabinetEnv(sensor_noise=False, camera=False, **kw)


@pytest.fixture(scope="module")
def env():
    e = _env()
    yield e
    e.close()


def _approach(env, kind, tip_x, y=0.0, yaw=0.0, obj_yaw=0.0, suction=True):
    x, _ = cell_center(2, 0)
    env.reset(seed=0, options={"scene": custom_scene([(kind, x, 0.0, obj_yaw)])})
    move_to(env, [tip_x - 0.03, y, 0.06], yaw=yaw, suction=False, speed=0.2)
    return move_to(env, [tip_x, y, 0.06], yaw=yaw, suction=suction, speed=0.02, settle=4)


def _face(kind):
    return cell_center(2, 0)[0] - OBJECT_KINDS[kind].radius


def test_pressure_atmospheric_with_suction_off(env):
    obs = _approach(env, "red_tea_box", _face("red_tea_box") + 0.001, suction=False)[-1][0]
    assert abs(obs["pressure"][0]) < 0.05


@pytest.mark.parametrize("kind", ["red_tea_box", "red_large_can", "red_small_can", "black"])
def test_seals_on_an_aligned_face(env, kind):
    obs, info = _approach(env, kind, _face(kind) + 0.001)[-1]
    assert obs["pressure"][0] < GRASP_PRESSURE_KPA
    assert info["privileged"]["held_object"] == "obj0"


def test_open_cup_does_not_reach_grasp_threshold(env):
    obs, info = _approach(env, "red_tea_box", _face("red_tea_box") - 0.02)[-1]
    assert GRASP_PRESSURE_KPA < obs["pressure"][0] < 0
    assert not info["privileged"]["target_held"]


def test_misaligned_yaw_does_not_seal(env):
    kind = "red_tea_box"
    trace = _approach(env, kind, _face(kind) + 0.002, yaw=np.radians(30))
    assert all(not i["privileged"]["target_held"] for _, i in trace)
    assert trace[-1][0]["pressure"][0] > GRASP_PRESSURE_KPA


def test_off_axis_can_does_not_seal(env):
    kind = "red_large_can"
    r = OBJECT_KINDS[kind].radius
    off = 0.012  # 1.2 cm off the axis: the cup touches the curved side obliquely
    tip_x = cell_center(2, 0)[0] - np.sqrt(r ** 2 - off ** 2) + 0.001
    trace = _approach(env, kind, tip_x, y=off)
    assert all(not i["privileged"]["target_held"] for _, i in trace)


def test_release_drops_and_pressure_returns_to_atmospheric(env):
    kind = "red_tea_box"
    _approach(env, kind, _face(kind) + 0.001)
    trace = move_to(env, [-0.04, 0.0, 0.06], suction=True, speed=0.05)
    assert trace[-1][1]["privileged"]["target_held"]
    x_held = trace[-1][1]["privileged"]["xyz"][0, 0]
    assert x_held < cell_center(2, 0)[0] - 0.03  # dragged along with the cup
    obs, _, _, _, info = env.step(make_action([-0.04, 0.0, 0.06], 0.0, False))
    assert not info["privileged"]["target_held"]  # the weld lets go at once
    obs, _, _, _, info = env.step(make_action([-0.04, 0.0, 0.06], 0.0, False))
    assert obs["pressure"][0] > GRASP_PRESSURE_KPA  # the line vents within 0.2 s
    trace = move_to(env, [-0.10, 0.0, 0.06], suction=False, speed=0.05)
    assert trace[-1][1]["privileged"]["xyz"][0, 0] == pytest.approx(x_held, abs=0.005)  # stays


def test_seal_breaks_beyond_the_hold_force():
    env = _env(suction=SuctionConfig(hold_force=0.2))  # less than the box's floor friction
    kind = "red_tea_box"
    _approach(env, kind, _face(kind) + 0.001)
    trace = move_to(env, [-0.05, 0.0, 0.06], suction=True, speed=0.05)
    assert not trace[-1][1]["privileged"]["target_held"]
    assert trace[-1][0]["pressure"][0] > GRASP_PRESSURE_KPA
    env.close()


def test_retract_to_home_and_release_in_goal_is_success():
    from forcediff.task import HOME_POSE

    env = _env()
    kind = "red_tea_box"
    _approach(env, kind, _face(kind) + 0.001)
    move_to(env, HOME_POSE[:3], suction=True, speed=0.05, settle=5)
    t_release = env.step(make_action(HOME_POSE[:3], 0.0, True))[4]["sim_time"]
    outcome, info = None, None
    for _ in range(20):
        _, reward, term, _, info = env.step(make_action(HOME_POSE[:3], 0.0, False))
        if term:
            outcome = info["outcome"]
            break
    assert outcome == Outcome.SUCCESS.value and reward == 1.0
    assert info["success_time"] == pytest.approx(t_release)
    env.close()


def test_release_away_from_home_is_not_success(env):
    kind = "red_tea_box"
    _approach(env, kind, _face(kind) + 0.001)
    move_to(env, [-0.02, 0.0, 0.06], suction=True, speed=0.05)
    for _ in range(20):
        info = env.step(make_action([-0.02, 0.0, 0.06], 0.0, False))[4]
    assert info["outcome"] == Outcome.RUNNING.value and info["success_time"] is None


def test_seal_break_judges_the_low_passed_pull(monkeypatch):
    """One 5 ms weld-force spike far above hold_force (a solver impact) keeps the seal; a
    pull above hold_force sustained for a few tens of ms breaks it."""
    from forcediff.sim.suction import Suction

    env = _env()
    kind = "red_tea_box"
    _approach(env, kind, _face(kind) + 0.001)
    s, d, dt = env.suction, env.data, env.model.opt.timestep
    hold = s.cfg.hold_force
    assert s.state.held == 0
    forces = iter([5 * hold] + [0.5 * hold] * 20)
    monkeypatch.setattr(Suction, "_weld_force", lambda self, data: next(forces))
    for _ in range(21):
        s.step(d, True, dt)
    assert s.state.held == 0  # the spike alone does not peel the lip
    monkeypatch.setattr(Suction, "_weld_force", lambda self, data: 3 * hold)
    n = 0
    while s.state.held == 0 and n < 100:
        s.step(d, True, dt)
        n += 1
    assert s.state.held == -1
    assert 0.01 <= n * dt <= 0.04  # ≈ hold_tau * ln 1.5 = 20 ms at 3x the hold force
    env.close()
