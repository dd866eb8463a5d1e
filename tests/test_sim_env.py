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
