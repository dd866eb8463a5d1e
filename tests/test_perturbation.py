"""Perturbed execution of demonstrations: the executed command is the recorded one plus a
linear ramp to the chunk's offset, the recording keeps the agent's command, offsets are
reproducible per seed and bounded, and collection and the task config pass the settings on."""

import numpy as np
import pytest
from conftest import compose_train_config
from hydra.utils import instantiate

from forcediff.collect import collect_demos
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.perturbation import (
    OVERSHOOT_ZONE,
    PERTURBATION_SALT,
    Perturbation,
    PerturbedExecution,
    carrying_to_home,
    offset_ramp,
    perturbed_env_spec,
    sample_offset,
    sample_overshoot,
)
from forcediff.rollout import run_episode
from forcediff.schema import CONTROL_DT
from forcediff.task import HOME_POS_TOL, HOME_POSE, at_home, train_seed

ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 1, "success_step": 40,
       "max_steps": 60}
AGENT = {"_target_": "_trace_env.CountingAgent"}


def _brute_force_draws(seed: int, n: int, p: float, draw) -> int:
    """How many of ``n`` draws of a generator seeded ``seed`` hit probability ``p``, each hit
    consuming what ``draw(rng)`` consumes (the reference for the samplers' streams)."""
    rng, hits = np.random.default_rng(seed), 0
    for _ in range(n):
        if rng.random() < p:
            hits += 1
            draw(rng)
    return hits


def test_ramp_reaches_the_offset_at_the_chunk_end():
    r = offset_ramp(np.array([0.008, -0.004]), 4)
    np.testing.assert_allclose(r, [[0.002, -0.001], [0.004, -0.002], [0.006, -0.003], [0.008, -0.004]])


def test_offsets_follow_p_chunk_and_the_clip():
    rng = np.random.default_rng(0)
    assert not np.any(sample_offset(rng, Perturbation(p_chunk=0.0)))
    cfg = Perturbation(p_chunk=1.0, sigma=0.02, max_offset=0.01)
    norms = [np.linalg.norm(sample_offset(rng, cfg)) for _ in range(500)]
    assert max(norms) <= 0.01 + 1e-12 and min(norms) > 0
    # the clipped share is the Rayleigh tail P(|d| > 0.01) = exp(-0.01^2 / (2 * 0.02^2))
    assert abs(np.mean(np.isclose(norms, 0.01)) - np.exp(-0.125)) < 0.04
    # the share of perturbed chunks matches a brute-force count on the same generator
    cfg = Perturbation(p_chunk=0.3)
    a = np.random.default_rng(5)
    got = sum(bool(np.any(sample_offset(a, cfg))) for _ in range(400))
    want = _brute_force_draws(5, 400, 0.3, lambda rng: rng.normal(size=2))
    assert got == want and 90 < got < 150


def test_overshoot_offsets_point_out_along_x_within_the_range():
    rng = np.random.default_rng(1)
    assert not np.any(sample_overshoot(rng, Perturbation(p_overshoot=0.0)))
    cfg = Perturbation(p_overshoot=1.0, overshoot_min=0.03, overshoot_max=0.08)
    d = np.array([sample_overshoot(rng, cfg) for _ in range(300)])
    assert np.all(d[:, 1] == 0.0) and np.all((-0.08 <= d[:, 0]) & (d[:, 0] <= -0.03))
    assert d[:, 0].std() > 0.01          # spread over the range, not one value
    # the share of offset episodes matches a brute-force count on the same generator
    cfg = Perturbation(p_overshoot=0.5)
    a = np.random.default_rng(9)
    got = sum(bool(np.any(sample_overshoot(a, cfg))) for _ in range(200))
    want = _brute_force_draws(9, 200, 0.5, lambda rng: rng.uniform())
    assert got == want and 70 < got < 130


def test_the_carry_to_home_is_its_last_stretch_with_the_target_held():
    home = HOME_POSE.copy()
    def at(x, y=0.0):
        p = home.copy()
        p[0:2] = (x, y)
        return p
    assert carrying_to_home(at(HOME_POSE[0] + OVERSHOOT_ZONE - 0.005), True)
    assert not carrying_to_home(at(HOME_POSE[0] + OVERSHOOT_ZONE + 0.005), True)   # still further in
    assert not carrying_to_home(at(HOME_POSE[0] + 0.01), True)                      # at home
    assert carrying_to_home(at(HOME_POSE[0] + 0.01, 0.08), True)                    # beside home
    assert carrying_to_home(at(-0.19), True)                                        # past home
    assert not carrying_to_home(at(-0.08), False)                                   # nothing held


def test_an_overshoot_passes_home_with_the_target_and_the_expert_brings_it_back():
    """MuJoCo, empty shelf, the expert with its home dwell: the offset chunk carries the TCP past
    home; the recorded commands there lead back to home, and the episode still ends in success
    with the release at home."""
    from forcediff.rollout import Outcome
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert

    env = PerturbedExecution(CabinetEnv(sensor_noise=True, camera=False, n_obstacles=(0, 0),
                                        physics={"kp_lin": 1000.0, "damping_lin": 87.0}),
                             p_chunk=0.0, p_overshoot=1.0, overshoot_min=0.07, overshoot_max=0.08)
    try:
        agent = ScriptedExpert(env=env.unwrapped, home_dwell_s=1.6)
        r = run_episode(env, agent, seed=train_seed(0))
    finally:
        env.close()
    assert r.outcome == Outcome.SUCCESS, r.outcome
    k = env.overshoot_chunk
    assert k is not None and -0.08 <= env.executed_offsets[k][0] <= -0.07
    assert sum(bool(np.any(o)) for o in env.executed_offsets) == 1        # one chunk per episode
    tcp, act = r.episode["tcp_pose"], r.episode["action"]
    assert tcp[8 * k, 0] < HOME_POSE[0] + OVERSHOOT_ZONE and not at_home(tcp[8 * k])
    far = int(np.argmin(tcp[:, 0]))
    assert tcp[far, 0] < HOME_POSE[0] - HOME_POS_TOL and act[far, 7] == 1.0   # past home, held
    assert act[far, 0] > tcp[far, 0]                                    # ... the command leads back
    back = int(np.argmax([at_home(p) for p in tcp[far:]]))
    assert 0 < back <= 8, back                     # ... straight back at the carrying speed
    assert at_home(tcp[-1]) and act[-1, 7] == 0.0


def test_home_settle_radius_closes_in_on_home_before_the_dwell():
    """``ScriptedExpert(home_settle_m)``: back from an overshoot the TCP enters the home
    tolerance near its edge; inside it the expert commands HOME_POSE itself until the TCP is
    within the radius, and only then starts the dwell. The default starts the dwell at once."""
    from forcediff.rollout import Outcome
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert

    starts = {}
    for radius in (HOME_POS_TOL, 0.01):
        env = PerturbedExecution(CabinetEnv(sensor_noise=True, camera=False, n_obstacles=(0, 0),
                                            physics={"kp_lin": 1000.0, "damping_lin": 87.0}),
                                 p_chunk=0.0, p_overshoot=1.0, overshoot_min=0.07, overshoot_max=0.08)
        try:
            agent = ScriptedExpert(env=env.unwrapped, home_dwell_s=0.8, home_settle_m=radius)
            r = run_episode(env, agent, seed=train_seed(0))
        finally:
            env.close()
        assert r.outcome == Outcome.SUCCESS, (radius, r.outcome)
        events = {phase: round(t / CONTROL_DT) for t, phase in agent.events}
        tcp, act = r.episode["tcp_pose"], r.episode["action"]
        arrived = events["home"] + int(np.argmax([at_home(p) for p in tcp[events["home"]:]]))
        settle = events["settle"]
        starts[radius] = np.linalg.norm(tcp[settle, 0:3] - HOME_POSE[0:3])
        if radius == HOME_POS_TOL:
            assert settle - arrived < 8 and starts[radius] > 0.01     # the next chunk boundary
        else:
            assert starts[radius] <= radius
            closing = act[settle - 8:settle]                        # the chunk before the dwell
            assert at_home(tcp[settle - 8]) and np.linalg.norm(tcp[settle - 8, 0:3] - HOME_POSE[0:3]) > radius
            np.testing.assert_allclose(closing[:, 0:3], np.repeat(HOME_POSE[None, 0:3], 8, axis=0))
            assert np.all(closing[:, 7] == 1.0)
    for bad in (0.0, HOME_POS_TOL + 0.001, float("nan")):
        with pytest.raises(ValueError, match="home_settle_m"):
            ScriptedExpert(home_settle_m=bad)


@pytest.mark.parametrize("bad", [{"p_chunk": 1.5}, {"sigma": -0.001}, {"max_offset": float("nan")},
                                 {"chunk": 0}, {"p_overshoot": -0.1},
                                 {"overshoot_min": 0.05, "overshoot_max": 0.03}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match="perturbation"):
        Perturbation(**bad)


def test_unknown_field_is_named():
    with pytest.raises(ValueError, match="sigmaa"):
        perturbed_env_spec(ENV, {"sigmaa": 0.01})


def test_executed_command_is_the_recorded_one_plus_the_ramp():
    """ForceTraceEnv puts the TCP where it is commanded, so the recorded TCP minus the
    recorded (agent's) command is exactly the executed offset."""
    env = instantiate(perturbed_env_spec(ENV, {"p_chunk": 0.5, "sigma": 0.004}))
    assert isinstance(env, PerturbedExecution) and env.unwrapped is env.env
    from _trace_env import CountingAgent

    res = run_episode(env, CountingAgent(), seed=7, record=True)
    act, tcp = res.episode["action"], res.episode["tcp_pose"]
    clean = 0.001 * np.arange(1, len(act) + 1)
    np.testing.assert_allclose(act[:, 0], clean, atol=1e-7)  # the agent's commands, unperturbed
    executed = np.concatenate([offset_ramp(o, 8) for o in env.executed_offsets])[: len(act) - 1]
    np.testing.assert_allclose(tcp[1:, :2] - act[:-1, :2], executed, atol=1e-6)
    assert 0 < sum(bool(np.any(o)) for o in env.executed_offsets) < len(env.executed_offsets)
    # same seed, same offsets; the stream is salted (not the scene's own generator)
    first = [o.copy() for o in env.executed_offsets]
    run_episode(env, CountingAgent(), seed=7, record=False)
    np.testing.assert_array_equal(np.array(first), np.array(env.executed_offsets))
    ref = np.random.default_rng([7, PERTURBATION_SALT])
    assert np.allclose(first[0], sample_offset(ref, env.perturbation))


def test_collection_records_the_settings(tmp_path):
    out = tmp_path / "demos.zarr"
    collect_demos(out, 2, env=ENV, agent=AGENT, workers=1, progress=False,
                  perturbation={"p_chunk": 1.0, "sigma": 0.003})
    buf = ReplayBuffer.open(out, mode="r")
    meta = buf.episode_meta(0)
    assert meta["perturbation"] == {"p_chunk": 1.0, "sigma": 0.003, "max_offset": 0.012, "chunk": 8,
                                    "p_overshoot": 0.0, "overshoot_min": 0.03, "overshoot_max": 0.08}
    ep = buf.get_episode(1)
    assert not np.allclose(ep["tcp_pose"][1:, 0], ep["action"][:-1, 0])
    plain = tmp_path / "plain.zarr"
    collect_demos(plain, 1, env=ENV, agent=AGENT, workers=1, progress=False)
    assert "perturbation" not in ReplayBuffer.open(plain, mode="r").episode_meta(0)


def test_task_config_key_composes():
    from forcediff.workspace.config import validate_config

    cfg = compose_train_config(["+ablation=baseline", "scale=smoke",
                                "task.collect_perturbation={p_chunk: 0.2, sigma: 0.005}"])
    c = validate_config(cfg)
    assert dict(c.task.collect_perturbation) == {"p_chunk": 0.2, "sigma": 0.005}
