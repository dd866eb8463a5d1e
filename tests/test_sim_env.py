"""gymnasium API and schema conformance of CabinetEnv."""

import numpy as np
import pytest

from forcediff.safety import ImpulseStatus, Outcome
from forcediff.schema import OBS_KEYS, make_action, validate_step_arrays
from forcediff.task import HOME_POSE


@pytest.fixture(scope="module")
def env():
    from forcediff.sim import CabinetEnv

    e = CabinetEnv(sensor_noise=True)
    yield e
    e.close()


def test_reset_obs_matches_schema_and_space(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == set(OBS_KEYS)
    validate_step_arrays({k: v[None] for k, v in obs.items()}, keys=OBS_KEYS)
    assert env.observation_space.contains(obs)
    assert info["outcome"] == Outcome.RUNNING.value
    assert isinstance(info["impulse"], ImpulseStatus)
    np.testing.assert_allclose(obs["tcp_pose"][:3], HOME_POSE[:3], atol=2e-3)
    assert info["privileged"]["kinds"][0].startswith("red")


def test_step_returns_five_tuple_and_info(env):
    env.reset(seed=1)
    a = make_action([-0.10, 0.0, 0.06], 0.0, False)
    assert env.action_space.contains(a)
    obs, reward, terminated, truncated, info = env.step(a)
    assert env.observation_space.contains(obs)
    assert reward == 0.0 and not terminated and not truncated
    assert info["sim_time"] == pytest.approx(0.1)
    assert info["success_time"] is None
    for key in ("xyz", "yaw", "tilt", "target_pose", "target_held", "wrench_true", "tactile_true",
                "ee_contacts", "names", "kinds"):
        assert key in info["privileged"], key


def _rollout(env, seed, n=15):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for i in range(n):
        out.append(env.step(make_action([-0.12 + 0.02 * i, 0.01 * np.sin(i), 0.06], 0.0, False))[0])
    return out


def test_same_seed_same_observations_including_noise_and_camera(env):
    a, b = _rollout(env, 5), _rollout(env, 5)
    for oa, ob in zip(a, b):
        for k in OBS_KEYS:
            np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
    c = _rollout(env, 6, n=2)
    assert not np.array_equal(a[0]["camera"], c[0]["camera"])


def test_set_state_then_simulate_ahead_reproduces_step_exactly():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    env.reset(seed=2)
    for i in range(30):  # get into the clutter first
        env.step(make_action([-0.12 + 0.01 * i, 0.0, 0.06], 0.0, False))
    acts = [make_action([0.18 + 0.004 * k, 0.005 * k, 0.06], 0.05 * k, k > 4) for k in range(8)]
    snap = env.get_state()
    t0, mon0 = env._step_count, env.monitor.last
    with env.lookahead():
        pred = env.simulate_ahead(np.stack(acts))
    assert env._step_count == t0 and env.monitor.last is mon0  # clock and monitor untouched
    np.testing.assert_array_equal(env.data.qpos, snap.physics.qpos)
    for a, p in zip(acts, pred):
        info = env.step(a)[4]
        np.testing.assert_array_equal(info["privileged"]["wrench_true"], p["wrench"])
        np.testing.assert_array_equal(info["privileged"]["tactile_true"], p["tactile"])
        np.testing.assert_array_equal(info["privileged"]["xyz"], p["object_xyz"])
    assert max(p["f_net"] for p in pred) > 0.0  # the check was made in contact
    env.set_state(snap)
    np.testing.assert_array_equal(env.data.qpos, snap.physics.qpos)
    env.close()


def test_action_is_clipped_and_level_roll_pitch():
    from forcediff.sim import CabinetEnv
    from forcediff.sim.env import WORKSPACE_HIGH

    env = CabinetEnv(sensor_noise=False, camera=False)
    env.reset(seed=0)
    a = make_action([-5.0, 0.0, 0.06], 0.0, False)
    a[3:7] = [0.3, 0.2, 0.0, 0.93]  # roll/pitch requested: projected to yaw (here 0)
    obs, _, _, _, info = env.step(a)
    assert info["clipped"]
    np.testing.assert_allclose(obs["tcp_pose"][3:5], 0.0, atol=1e-7)
    assert info["privileged"]["setpoint"][0] >= -0.2 - 1e-9
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(7, np.float32))
    assert WORKSPACE_HIGH[2] < 0.32
    env.close()


def test_timeout_truncates():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False, max_episode_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, info = env.step(make_action([-0.12, 0.0, 0.06], 0.0, False))
    assert trunc and not term and info["outcome"] == Outcome.TIMEOUT.value
    with pytest.raises(RuntimeError, match="reset"):
        env.step(make_action([-0.12, 0.0, 0.06], 0.0, False))
    env.close()


def test_gymnasium_make_checker_render_and_close():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from forcediff.sim import ENV_ID

    env = gym.make(ENV_ID, render_size=(96, 96))
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    inner = env.unwrapped
    assert inner.renderers.camera_renderer is not None
    env.close()
    assert inner.renderers.camera_renderer is None and inner.renderers.external_renderer is None


def test_fisheye_warp_keeps_schema_and_changes_image():
    from forcediff.sim import CabinetEnv

    plain, fish = CabinetEnv(sensor_noise=False), CabinetEnv(sensor_noise=False, fisheye=True)
    a, b = plain.reset(seed=3)[0]["camera"], fish.reset(seed=3)[0]["camera"]
    assert b.shape == a.shape and b.dtype == np.uint8
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a[64, 64], b[64, 64])  # the centre is a fixed point
    plain.close()
    fish.close()


class _HoldAgent:
    name, version, n_obs_steps = "hold", "1", 1

    def reset(self, seed):
        pass

    def act(self, obs, info):
        return make_action([-0.10, 0.0, 0.06], 0.0, False)[None]


@pytest.mark.parametrize("broken_period, steps", [(1, 0), (4, 3)])
def test_impossible_sensor_reading_ends_the_sim_episode_as_fault(broken_period, steps):
    """A measured wrench that comes out NaN (a solver blow-up, a broken estimate) ends
    the episode as ``fault`` at that step, even at reset, through the rollout loop."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    real, calls = env._observe, []

    def observe_with_broken_wrench():  # reading 1 is reset's, reading k + 1 is step k's
        obs, true = real()
        calls.append(1)
        if len(calls) == broken_period:
            obs = {**obs, "wrench": obs["wrench"].copy()}
            obs["wrench"][1] = np.nan
        return obs, true

    env._observe = observe_with_broken_wrench
    res = run_episode(env, _HoldAgent(), seed=2, record=False)
    assert res.outcome == Outcome.FAULT and res.n_steps == steps and res.meta["outcome"] == "fault"
    with pytest.raises(RuntimeError, match="already ended with outcome 'fault'"):
        env.step(make_action([-0.10, 0.0, 0.06], 0.0, False))
    env.close()


def test_settings_blocks_from_mappings_reach_the_compiled_model():
    """physics/skin/suction/noise given as plain mappings (a Hydra config, a checkpoint's stored
    env) replace only the named fields; an unknown field is refused naming the block."""
    from forcediff.sim.env import NoiseConfig, PhysicsConfig, config_block

    assert config_block(PhysicsConfig, None, "physics") == PhysicsConfig()
    given = PhysicsConfig(kp_lin=1234.0)
    assert config_block(PhysicsConfig, given, "physics") is given
    soft = config_block(PhysicsConfig, {"kp_lin": 1500.0, "damping_lin": 87.0}, "physics")
    assert (soft.kp_lin, soft.damping_lin, soft.f_max) == (1500.0, 87.0, PhysicsConfig().f_max)
    with pytest.raises(ValueError, match=r"CabinetEnv noise: unknown field\(s\) \['wrench'\]"):
        config_block(NoiseConfig, {"wrench": 1.0}, "noise")
    import mujoco

    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False, physics={"kp_lin": 1500.0, "damping_lin": 87.0})
    env.reset(seed=0)
    m = env.model
    for name in ("act_x", "act_y", "act_z"):
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        assert m.actuator_gainprm[i, 0] == 1500.0 and m.actuator_biasprm[i, 1] == -1500.0
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "ee_x")
    assert m.dof_damping[m.jnt_dofadr[j]] == 87.0
    env.close()


class _CameraSteeredAgent:
    """Moves in y by the mean brightness of its newest camera frame: an episode whose actions
    depend on every camera frame its histories hold."""

    name, version, n_obs_steps = "camera_steered", "1", 2

    def reset(self, seed):
        self.inputs = []

    def act(self, obs_history, info):
        self.inputs.append(obs_history["camera"].copy())
        y = 0.02 * (float(obs_history["camera"][-1].mean()) / 255.0 - 0.5)
        pose = obs_history["tcp_pose"][-1]
        return np.stack([make_action([pose[0] + 0.004 * (i + 1), y, pose[2]], 0.0, False) for i in range(8)])


def test_skipping_unread_camera_frames_changes_nothing_in_a_simulated_episode():
    """The rollout loop renders only the frames a chunk request reads: the same actions, forces
    and agent inputs as rendering every step, with 2 frames of each 8-step chunk (the 2 the
    next request reads; and the reset frame) instead of 8."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv

    runs = {}
    for skip in (True, False):
        env, agent = CabinetEnv(sensor_noise=True, n_obstacles=(4, 6)), _CameraSteeredAgent()
        res = run_episode(env, agent, seed=7, record=False, max_steps=24, skip_unread_camera=skip)
        runs[skip] = (res, agent.inputs, env.timing["frames"])
        env.close()
    (res, inputs, frames), (res0, inputs0, frames0) = runs[True], runs[False]
    for k in ("action", "f_net", "f_peak", "tcp_pos"):
        np.testing.assert_array_equal(res.traces[k], res0.traces[k])
    assert len(inputs) == len(inputs0) == 3 and all(np.array_equal(a, b) for a, b in zip(inputs, inputs0))
    assert inputs[1].std() > 0   # real rendered frames, not blanks
    assert frames0 == 1 + 24 and frames == 1 + 2 * 3


def test_privileged_yaw_is_each_objects_yaw():
    from forcediff.schema import quat_to_yaw, quat_wxyz_to_xyzw
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    env.reset(seed=3)
    for _ in range(3):
        env.step(make_action([-0.05, 0.02, 0.06], 0.1, False))
    priv = env.privileged()
    one_by_one = [quat_to_yaw(quat_wxyz_to_xyzw(env.data.xquat[b])) for b in env.obj_body]
    assert priv["yaw"].shape == (len(env.obj_body),)
    np.testing.assert_array_equal(priv["yaw"], np.array(one_by_one))
    env.close()
