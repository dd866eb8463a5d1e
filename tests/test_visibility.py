"""The ``visible_objects`` perception key (forcediff/sim/visibility.py): pixel counts from the
renderer's segmentation, poses only of objects the image shows, and the rollout loop handing it
only to an agent that asks (never to a policy, never into a recorded episode)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from forcediff.rollout import ObsHistory, perception_keys_of, run_episode
from forcediff.schema import (
    MAX_SCENE_OBJECTS,
    OBS_KEYS,
    PERCEPTION_FIELDS,
    VISIBLE_BOX,
    VISIBLE_HALF_WIDTH,
    VISIBLE_PIXELS,
    VISIBLE_POS,
    VISIBLE_YAW,
    make_action,
)
from forcediff.sim.visibility import object_pixels, visible_objects_table
from forcediff.task import HOME_POSE, train_seed

GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
DESK_ENV = {"sensor_noise": True, "n_obstacles": (16, 20), "physics": {"kp_lin": 1000.0, "damping_lin": 87.0}}


def test_object_pixels_counts_geoms_of_each_object():
    seg = np.full((4, 5, 2), -1, np.int32)
    seg[0, :3] = (2, GEOM)          # geom 2 -> object 0: 3 px
    seg[1, :] = (5, GEOM)           # geom 5 -> object 1: 5 px
    seg[2, :2] = (4, GEOM)          # geom 4 -> object 0 (a second geom of it): 2 px
    seg[3, 0] = (1, GEOM)           # geom 1: the floor, no object
    seg[3, 1] = (5, int(mujoco.mjtObj.mjOBJ_SITE))   # not a geom: ignored
    geom_object = np.array([-1, -1, 0, -1, 0, 1])
    px = object_pixels(seg, geom_object)
    assert px.shape == (MAX_SCENE_OBJECTS,)
    assert px[0] == 5 and px[1] == 5 and px[2:].sum() == 0


def test_table_gives_poses_only_of_seen_objects():
    xyz = np.array([[0.49, 0.07, 0.06], [0.2, -0.1, 0.07], [0.3, 0.0, 0.05]])
    t = visible_objects_table(np.array([20, 0, 3]), xyz, np.array([0.1, 0.2, -0.3]),
                              np.array([0.037, 0.033, 0.029]), np.array([True, False, False]))
    assert t.shape == PERCEPTION_FIELDS["visible_objects"].shape and t.dtype == np.float32
    np.testing.assert_array_equal(t[:4, VISIBLE_PIXELS], [20, 0, 3, 0])
    np.testing.assert_allclose(t[0, VISIBLE_POS], xyz[0], rtol=1e-6)
    assert t[0, VISIBLE_YAW] == pytest.approx(0.1) and t[0, VISIBLE_BOX] == 1.0
    assert t[2, VISIBLE_HALF_WIDTH] == pytest.approx(0.029) and t[2, VISIBLE_BOX] == 0.0
    assert np.isnan(t[1, 1:]).all() and np.isnan(t[3:, 1:]).all()
    with pytest.raises(ValueError, match="MAX_SCENE_OBJECTS"):
        n = MAX_SCENE_OBJECTS + 1
        visible_objects_table(np.ones(n), np.zeros((n, 3)), np.zeros(n), np.zeros(n), np.zeros(n))


def test_env_key_counts_the_target_red_and_reports_true_poses():
    """Against an independent count: the target is the only red object, so its segmentation
    pixels equal the image's red pixels; every seen object's pose is the simulator's."""
    from forcediff.operator.perception import red_mask
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(**DESK_ENV)
    env.enable_perception(("visible_objects",))
    seen_target = 0
    for i in (0, 2, 3):
        obs, info = env.reset(seed=train_seed(i))
        table = obs["visible_objects"]
        assert table[0, VISIBLE_PIXELS] == red_mask(obs["camera"]).sum()
        seen_target += table[0, VISIBLE_PIXELS] > 0
        seen = np.flatnonzero(table[:, VISIBLE_PIXELS] > 0)
        assert 0 < len(seen) < len(info["privileged"]["xyz"])
        np.testing.assert_allclose(table[seen, VISIBLE_POS], info["privileged"]["xyz"][seen], atol=1e-6)
        unseen = np.setdiff1d(np.arange(len(info["privileged"]["xyz"])), seen)
        assert np.isnan(table[unseen, VISIBLE_POS]).all()
    assert seen_target == 2                   # train_seed 0 and 2 show it at home, 3 does not
    env.close()
    with pytest.raises(ValueError, match="unknown perception"):
        CabinetEnv().enable_perception(("x_ray",))
    with pytest.raises(ValueError, match="plain eye-in-hand"):
        CabinetEnv(fisheye=True).enable_perception(("visible_objects",))


class _Hold:
    name, version, n_obs_steps = "hold", "0", 2

    def __init__(self, keys=()):
        self.perception_keys = keys
        self.seen: list[set] = []

    def reset(self, seed):
        pass

    def act(self, obs, info):
        self.seen.append(set(obs))
        return make_action(HOME_POSE[:3], 0.0, False)[None].repeat(4, 0)


def test_loop_hands_perception_keys_only_to_an_agent_that_asks_and_never_records_them():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(**DESK_ENV)
    policy_like, reader = _Hold(), _Hold(("visible_objects",))
    run_episode(env, reader, seed=train_seed(0), max_steps=8)
    r = run_episode(env, policy_like, seed=train_seed(0), max_steps=8)   # same env, now producing it
    assert all(s == set(OBS_KEYS) for s in policy_like.seen)
    assert all(s == set(OBS_KEYS) | {"visible_objects"} for s in reader.seen)
    r2 = run_episode(env, reader, seed=train_seed(0), max_steps=8, record=True)
    assert set(r.episode) == set(r2.episode) and "visible_objects" not in r2.episode
    env.close()
    with pytest.raises(ValueError, match="cannot produce"):
        perception_keys_of(reader, object())
    with pytest.raises(ValueError, match="unknown perception"):
        perception_keys_of(_Hold(("x_ray",)), env)
    h = ObsHistory(2)
    h.reset({"tcp_pose": np.zeros(7), "visible_objects": np.zeros((35, 7))})
    assert set(h.stacked()) == {"tcp_pose"}
