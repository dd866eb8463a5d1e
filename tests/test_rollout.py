"""The shared rollout loop: horizon stacking, chunk execution, outcome from the env, traces,
recording into a replay buffer."""

import numpy as np
import pytest
from _trace_env import BatchCountingAgent, CountingAgent, ForceTraceEnv

from forcediff.rollout import LockstepEpisode, ObsHistory, run_episode, run_lockstep
from forcediff.safety import Outcome
from forcediff.schema import N_ACTION_STEPS, validate_step_arrays


def test_net_force_above_limit_ends_episode_at_the_right_step():
    # 0 N for 5 steps, then 30 N: the 8-sample mean reaches 26 N after ceil(26*8/30) = 7
    # samples of 30 N, i.e. at step 5 + 7 = 12 (obs after step t reads trace[t]).
    env = ForceTraceEnv(net_trace=[0.0] * 6 + [30.0] * 100)
    res = run_episode(env, CountingAgent(), seed=1)
    assert res.outcome == Outcome.EXCESSIVE_FORCE
    assert res.n_steps == 12
    assert res.limit == "net"
    assert res.traces["i_net"][-1] >= 20.8 > res.traces["i_net"][-2]


def test_peak_force_limit_fires_separately_from_net():
    env = ForceTraceEnv(peak_trace=[0.0] * 3 + [7.0] * 100)
    res = run_episode(env, CountingAgent(), seed=1)
    # 7 N x k / 8 >= 6 N  ->  k = 7 samples: steps 3..9
    assert res.outcome == Outcome.EXCESSIVE_FORCE and res.limit == "peak"
    assert res.n_steps == 9


def test_force_just_below_limit_times_out():
    env = ForceTraceEnv(net_trace=[25.9] * 2000, max_steps=50)
    res = run_episode(env, CountingAgent(), seed=1)
    assert res.outcome == Outcome.TIMEOUT and res.n_steps == 50


def test_success_time_and_traces():
    env = ForceTraceEnv(success_seeds={3}, success_step=13)
    res = run_episode(env, CountingAgent(), seed=3)
    assert res.outcome == Outcome.SUCCESS and res.success_time == pytest.approx(1.3)
    assert res.n_steps == 13
    assert res.traces["f_net"].shape == (14,) and res.traces["tcp_pos"].shape == (14, 3)
    assert res.traces["action"].shape == (13, 8)
    np.testing.assert_allclose(res.traces["tcp_pos"][1:, 0], 0.001 * np.arange(1, 14), atol=1e-7)


def test_grasp_and_target_held_traces_follow_pressure_and_privileged_state():
    """grasp is the binary grasp signal of every observation (line pressure below -6.9 kPa);
    target_held follows the env's privileged state, and is absent where the env has none."""
    pressure = [0.0, -2.0, -6.8, -7.0, -60.0, -60.0, -3.0]
    held = [False, False, False, True, True, True, False]
    env = ForceTraceEnv(pressure_trace=pressure, held_trace=held)
    res = run_episode(env, CountingAgent(), seed=1, max_steps=6)
    assert res.traces["grasp"].tolist() == [False, False, False, True, True, True, False]
    assert res.traces["target_held"].tolist() == held
    plain = run_episode(ForceTraceEnv(pressure_trace=pressure), CountingAgent(), seed=1, max_steps=6)
    assert plain.traces["grasp"].tolist() == res.traces["grasp"].tolist()
    assert "target_held" not in plain.traces


def test_history_is_padded_with_first_frame_and_chunks_are_executed_whole():
    agent = CountingAgent(chunk=N_ACTION_STEPS)
    env = ForceTraceEnv(max_steps=20)
    res = run_episode(env, agent, seed=0)
    assert res.n_steps == 20
    assert len(agent.calls) == 3  # steps 0, 8, 16
    first = agent.calls[0]["tcp_pose"]
    assert first.shape == (2, 7) and np.array_equal(first[0], first[1])
    second = agent.calls[1]["tcp_pose"]  # frames after 7 and 8 actions
    np.testing.assert_allclose(second[:, 0], [0.007, 0.008], atol=1e-7)


def test_simulated_latency_holds_command_and_skips_past_actions():
    agent = CountingAgent(chunk=8)
    env = ForceTraceEnv(max_steps=16)
    res = run_episode(env, agent, seed=0, latency_steps=2)
    x = res.traces["action"][:, 0] * 1000
    # chunk 1 (actions 1..8) whole; then 2 steps holding 8; chunk 2 = 9..16 minus its first 2
    np.testing.assert_allclose(x, [1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 11, 12, 13, 14, 15, 16], atol=1e-4)


def test_obs_history_rejects_zero_horizon():
    with pytest.raises(ValueError, match="n_obs_steps"):
        ObsHistory(0)


def test_bad_chunk_shape_names_the_agent():
    agent = CountingAgent()
    agent.act = lambda h, i: np.zeros((8, 7), np.float32)
    with pytest.raises(ValueError, match="counting.*\\(8, 7\\)"):
        run_episode(ForceTraceEnv(max_steps=5), agent, seed=0)


def test_recorded_episode_matches_schema_and_lands_in_buffer(tmp_path):
    from forcediff.data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.create(tmp_path / "b.zarr")
    res = run_episode(ForceTraceEnv(success_seeds={5}, success_step=11), CountingAgent(), seed=5,
                      buffer=buf, meta={"note": "x"})
    assert validate_step_arrays(res.episode) == 11
    assert buf.n_episodes == 1 and buf.n_steps == 11
    meta = buf.episode_meta(0)
    assert meta["seed"] == 5 and meta["outcome"] == "success" and meta["length"] == 11
    assert meta["agent"] == "counting" and meta["source"] == "sim" and meta["note"] == "x"
    ep = buf.get_episode(0)
    np.testing.assert_array_equal(ep["action"], res.episode["action"])


def test_rollout_is_deterministic_given_seed_and_agent():
    a = run_episode(ForceTraceEnv(max_steps=12), CountingAgent(), seed=4)
    b = run_episode(ForceTraceEnv(max_steps=12), CountingAgent(), seed=4)
    for k in a.episode:
        np.testing.assert_array_equal(a.episode[k], b.episode[k])


def _lockstep(envs, agents, seeds, **options):
    """Run ``seeds`` through run_lockstep; slot s uses agents[s]. Returns {seed: result}, slot order."""
    queue, got, order = list(seeds), {}, []

    def next_episode(slot):
        if not queue:
            return None
        seed = queue.pop(0)
        order.append((slot, seed))
        return LockstepEpisode(agents[slot], seed, lambda r, s=seed: got.__setitem__(s, r), dict(options))

    assert run_lockstep(envs, next_episode) == len(seeds)
    return got, order


def _env_for_lockstep():
    # seeds 0, 3, 6: success at step 13; others: 30 N from step 10 -> excessive force at 17; cut at 40
    return ForceTraceEnv(net_trace=[0.0] * 10 + [30.0] * 100, success_every=3, success_step=13, max_steps=40)


def test_lockstep_gives_every_episode_what_run_episode_gives_it_and_refills_slots():
    seeds = list(range(7))
    ref = {s: run_episode(_env_for_lockstep(), CountingAgent(), seed=s, record=True) for s in seeds}
    got, order = _lockstep([_env_for_lockstep() for _ in range(3)], [CountingAgent() for _ in range(3)],
                           seeds, record=True)
    assert sorted(got) == seeds
    assert [slot for slot, _ in order[:3]] == [0, 1, 2] and len(order) == 7   # 4 refills
    assert {r.outcome for r in ref.values()} == {Outcome.SUCCESS, Outcome.EXCESSIVE_FORCE}
    for s in seeds:
        a, b = ref[s], got[s]
        assert ((a.outcome, a.n_steps, a.limit, a.success_time)
                == (b.outcome, b.n_steps, b.limit, b.success_time))
        assert a.meta == b.meta
        for k in a.traces:
            np.testing.assert_array_equal(a.traces[k], b.traces[k])
        for k in a.episode:
            np.testing.assert_array_equal(a.episode[k], b.episode[k])


def test_lockstep_batches_a_shared_batch_agent_once_per_round():
    agent = BatchCountingAgent()
    seeds = list(range(5))
    got, _ = _lockstep([_env_for_lockstep() for _ in range(2)], [agent, agent], seeds)
    ref = {s: run_episode(_env_for_lockstep(), CountingAgent(), seed=s) for s in seeds}
    for s in seeds:
        assert (got[s].outcome, got[s].n_steps) == (ref[s].outcome, ref[s].n_steps)
        np.testing.assert_array_equal(got[s].traces["action"], ref[s].traces["action"])
    assert max(len(b) for b in agent.batches) == 2          # both slots in one call
    assert sum(len(b) for b in agent.batches) == sum(-(-ref[s].n_steps // 8) for s in seeds)


def test_lockstep_round_hook_sees_the_running_episodes_before_each_batch():
    agent = BatchCountingAgent()
    seen = []
    queue = list(range(5))

    def next_episode(slot):
        return LockstepEpisode(agent, queue.pop(0), lambda r: None) if queue else None

    assert run_lockstep([_env_for_lockstep() for _ in range(2)], next_episode, on_round=seen.append) == 5
    assert len(seen) == len(agent.batches)                        # one call per round
    assert seen == [len(b) for b in agent.batches]                # ... with that round's batch size
    assert seen[0] == 2 and seen[-1] == 1                         # the last episode runs alone


def test_share_idle_cores_gives_a_worker_the_cores_of_finished_peers():
    import multiprocessing as mp

    import torch

    from forcediff.workspace.evaluate import share_idle_cores

    before = torch.get_num_threads()
    running = mp.get_context("spawn").Value("i", 2)
    hook = share_idle_cores(running, cores=2, threads=1)
    try:
        hook(8)
        assert torch.get_num_threads() == 1                       # both workers running
        running.value = 1
        hook(3)
        assert torch.get_num_threads() == 2                       # the peer is done
    finally:
        torch.set_num_threads(before)


def test_lockstep_refuses_a_plain_agent_shared_by_two_slots():
    agent = CountingAgent()
    with pytest.raises(ValueError, match="counting.*act_batch"):
        _lockstep([_env_for_lockstep() for _ in range(2)], [agent, agent], [0, 1])


class _SkippingEnv(ForceTraceEnv):
    """ForceTraceEnv with the simulator's ``skip_camera_once``: a skipped step's camera is None."""

    def reset(self, seed=None, options=None):
        self.skip, self.rendered = False, []
        return super().reset(seed=seed, options=options)

    def skip_camera_once(self):
        self.skip = True

    def step(self, action):
        out = super().step(action)
        if self.skip:
            out[0]["camera"] = None
        else:
            self.rendered.append(self.t)
        self.skip = False
        return out


@pytest.mark.parametrize("chunk,n_obs,latency", [(8, 2, 0), (8, 2, 2), (5, 3, 1), (1, 2, 0)])
def test_unread_camera_frames_are_skipped_without_changing_the_episode(chunk, n_obs, latency):
    runs = {}
    for skip in (True, False):
        env, agent = _SkippingEnv(max_steps=21), CountingAgent(chunk=chunk, n_obs_steps=n_obs)
        res = run_episode(env, agent, seed=3, record=False, latency_steps=latency, skip_unread_camera=skip)
        runs[skip] = (res, agent.calls, env.rendered)
    (res, calls, rendered), (res0, calls0, rendered0) = runs[True], runs[False]
    np.testing.assert_array_equal(res.traces["action"], res0.traces["action"])
    assert len(calls) == len(calls0)
    for a, b in zip(calls, calls0):   # the agent saw the same histories, camera included
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert rendered0 == list(range(1, 22))
    # exactly the frames a chunk request reads (or would, had the episode gone on): the n_obs
    # steps before each request; with a latency, the held steps stand in for the skipped actions
    asked = np.cumsum([0] + [chunk] * 30)
    read = {t for a in asked for t in range(a - n_obs + 1, a + 1) if 1 <= t <= 21}
    assert set(rendered) == read
    if chunk > n_obs:
        assert len(rendered) < len(rendered0)


def test_cameras_render_on_every_step_when_recorded_or_watched():
    for kw in ({"record": True}, {"record": False, "on_step": lambda o, i: None}):
        env = _SkippingEnv(max_steps=12)
        run_episode(env, CountingAgent(chunk=8), seed=1, **kw)
        assert env.rendered == list(range(1, 13))


def test_history_refuses_a_skipped_frame_in_its_window():
    h = ObsHistory(2)
    frame = {"camera": np.zeros((2, 2, 3), np.uint8), "wrench": np.zeros(6, np.float32)}
    h.reset(frame)
    h.push({**frame, "camera": None})
    with pytest.raises(RuntimeError, match="camera"):
        h.stacked()
