"""Chunk hand-off: the cross-fade of ``blend`` is continuous at boundaries, ``ensemble`` equals a
brute-force weighted average, ``none`` is today's whole-chunk execution; the rollout loop (one
episode and lockstep), the robot's async agent and the chunk-jump measure."""

import numpy as np
import pytest
from _trace_env import CountingAgent, ForceTraceEnv

from forcediff.analysis.records import EpisodeRecord, summarize
from forcediff.handoff import BlendPlan, EnsemblePlan, ExecutionConfig, chunk_jumps, mix_actions
from forcediff.rollout import LockstepEpisode, run_episode, run_lockstep
from forcediff.schema import yaw_to_quat


def chunk(x0, vx, n=8, y=0.0, vy=0.0, yaw=0.0, g=1.0):
    """(n, 8) actions on a straight line from (x0, y) at (vx, vy) m per step."""
    a = np.zeros((n, 8), np.float32)
    a[:, 0] = x0 + vx * np.arange(n)
    a[:, 1] = y + vy * np.arange(n)
    a[:, 2] = 0.06
    a[:, 3:7] = yaw_to_quat(yaw)
    a[:, 7] = g
    return a


def steps_of(pos):
    return np.linalg.norm(np.diff(np.asarray(pos, np.float64), axis=0), axis=1)


def test_blend_cross_fades_linearly_over_the_blend_steps():
    B = 4
    plan = BlendPlan(B)
    old, new = chunk(0.0, 0.001), chunk(0.004 + 0.010, 0.001)   # new: 10 mm ahead of the old plan
    assert plan.wants_chunk(0)
    plan.add(old, 0, 0)
    assert [plan.wants_chunk(t) for t in (0, 3, 4)] == [False, False, True]
    executed = [plan.action(t)[0] for t in range(4)]
    plan.add(new, 4, 4)
    x = np.array(executed + [plan.action(t)[0] for t in range(4, 12)])
    alpha = np.arange(1, B + 1) / (B + 1)
    expected = np.r_[old[:4, 0], (1 - alpha) * old[4:, 0] + alpha * new[:4, 0], new[4:, 0]]
    np.testing.assert_allclose(x, expected, atol=1e-7)
    # each step of the fade moves the same 1/(B+1) of the 10 mm offset on top of the 1 mm/step
    np.testing.assert_allclose(np.diff(x)[3:8], 0.001 + 0.010 / (B + 1), atol=1e-6)
    assert plan.action(12) is None and plan.n_chunks == 2


def test_blend_is_continuous_at_boundaries_on_random_chunk_pairs():
    """Max step across the boundary ≤ the larger of the two chunks' own steps + offset / (B + 1):
    the jump a hard switch makes in one step is spread over B + 1 steps."""
    rng = np.random.default_rng(0)
    for B in (1, 2, 4, 6):
        for _ in range(50):
            old = chunk(0.0, rng.uniform(-0.004, 0.004), y=0.0, vy=rng.uniform(-0.004, 0.004))
            new = chunk(rng.uniform(-0.02, 0.02), rng.uniform(-0.004, 0.004),
                        y=rng.uniform(-0.02, 0.02), vy=rng.uniform(-0.004, 0.004))
            plan = BlendPlan(B)
            plan.add(old, 0, 0)
            s = 8 - B
            seq = [plan.action(t)[:3] for t in range(s)]
            plan.add(new, s, s)
            seq = np.array(seq + [plan.action(t)[:3] for t in range(s, s + 8)])
            own = max(steps_of(old[:, :3]).max(), steps_of(new[:, :3]).max())
            offset = np.linalg.norm(new[:B, :3].astype(np.float64) - old[s:, :3], axis=1).max()
            blended = steps_of(seq[s - 1:s + B + 1]).max()
            assert blended <= own + offset / (B + 1) + 1e-6


def test_blend_of_quaternions_and_suction_stays_a_valid_command():
    plan = BlendPlan(3)
    plan.add(chunk(0, 0, yaw=0.0, g=1.0), 0, 0)
    plan.add(chunk(0, 0, yaw=0.4, g=0.0), 5, 5)
    for t in range(5, 13):
        a = plan.action(t)
        assert np.linalg.norm(a[3:7]) == pytest.approx(1.0, abs=1e-6) and 0.0 <= a[7] <= 1.0
    np.testing.assert_allclose(plan.action(9)[3:7], yaw_to_quat(0.4), atol=1e-6)


def test_ensemble_equals_a_brute_force_weighted_average():
    rng = np.random.default_rng(3)
    m = 0.3
    plan = EnsemblePlan(every=1, decay=m)
    chunks = {}
    for t in range(20):
        assert plan.wants_chunk(t)
        c = chunk(rng.uniform(0, 0.1), rng.uniform(-0.003, 0.003), yaw=rng.uniform(-0.3, 0.3),
                  g=float(rng.integers(0, 2)))
        chunks[t] = c
        plan.add(c, t, t)
        got = plan.action(t)
        # brute force: every chunk that has an action for step t, oldest first, weight exp(-m i)
        preds = [chunks[s][t - s] for s in sorted(chunks) if 0 <= t - s < 8]
        w = np.exp(-m * np.arange(len(preds)))
        w /= w.sum()
        pos = sum(wi * p[:3].astype(np.float64) for wi, p in zip(w, preds))
        grip = sum(wi * float(p[7]) for wi, p in zip(w, preds))
        q = sum(wi * (p[3:7] if np.dot(p[3:7], preds[0][3:7]) >= 0 else -p[3:7]) for wi, p in zip(w, preds))
        np.testing.assert_allclose(got[:3], pos, atol=1e-6)
        assert got[7] == pytest.approx(grip, abs=1e-6)
        np.testing.assert_allclose(got[3:7], q / np.linalg.norm(q), atol=1e-6)
        assert len(preds) == min(t + 1, 8)


def test_ensemble_replans_every_k_steps():
    plan = EnsemblePlan(every=3)
    due = []
    for t in range(10):
        due.append(plan.wants_chunk(t))
        if due[-1]:
            plan.add(chunk(0, 0), t, t)
    assert due == [True, False, False, True, False, False, True, False, False, True]
    assert EnsemblePlan(every=3).wants_chunk(5, lead=0)   # nothing planned: due at once
    np.testing.assert_allclose(mix_actions(chunk(0, 0.01, n=2), [1.0, 1.0])[0], 0.005)


def test_config_block_and_its_checks():
    cfg = ExecutionConfig.from_mapping({"handoff": "blend", "blend_steps": 2, "ensemble_every": None})
    assert cfg.handoff == "blend" and cfg.blend_steps == 2 and cfg.ensemble_every == 1
    with pytest.raises(ValueError, match="none"):
        ExecutionConfig(handoff="smooth")
    with pytest.raises(ValueError, match="unknown execution"):
        ExecutionConfig.from_mapping({"handof": "blend"})
    with pytest.raises(ValueError, match="no ChunkPlan"):
        ExecutionConfig().plan()


def test_chunk_jumps_hand_computed():
    a = np.zeros((7, 8), np.float32)
    a[:, 0] = np.array([0, 1, 2, 3, 10, 11, 12]) / 1000.0
    starts = np.array([1, 0, 0, 0, 1, 0, 0], bool)
    j = chunk_jumps(a, starts)
    # steps 1,1,1,7,1,1 mm; jumps at t=2..6: 0,0,6,6,0
    assert j["boundary_jump_mm"] == pytest.approx(6.0, abs=1e-4)
    assert j["within_jump_mm"] == pytest.approx(1.5, abs=1e-4)
    assert j["max_jump_mm"] == pytest.approx(6.0, abs=1e-4)
    assert np.isnan(chunk_jumps(a[:2], starts[:2])["max_jump_mm"])


class Planner:
    """A chunk of 8 for steps s .. s+7 (s from the env clock): x = (s + i) mm plus 10 mm per
    call, so successive chunks disagree by 10 mm; logs (chunk, s)."""

    name, version, n_obs_steps = "planner", "1", 2

    def __init__(self, env=None):
        self.log = []

    def reset(self, seed):
        self.log = []

    def act(self, obs_history, info):
        s = int(round(float(info.get("sim_time", 0.0)) * 10))
        c = chunk(0.001 * s + 0.010 * len(self.log), 0.001)
        self.log.append((c, s))
        return c


@pytest.mark.parametrize("cfg, requests", [
    (ExecutionConfig(handoff="blend", blend_steps=4), [0, 4, 8, 12]),
    (ExecutionConfig(handoff="ensemble", ensemble_every=2), [0, 2, 4, 6, 8, 10, 12, 14]),
])
def test_rollout_loop_executes_the_plan_of_the_chunks_it_was_given(cfg, requests):
    agent = Planner()
    res = run_episode(ForceTraceEnv(max_steps=16), agent, seed=0, execution=cfg)
    assert [s for _, s in agent.log] == requests
    plan, arriving = cfg.plan(), {s: c for c, s in agent.log}
    for t in range(16):   # replay: every chunk joins the plan at the step it was requested
        if t in arriving:
            plan.add(arriving[t], t, t)
        np.testing.assert_array_equal(res.traces["action"][t], plan.action(t))
    np.testing.assert_array_equal(np.flatnonzero(res.traces["chunk_start"]), requests)
    assert res.execution["handoff"] == cfg.handoff and res.execution["chunks"] == len(requests)


def test_blend_makes_the_boundary_jump_smaller_than_whole_chunks():
    ex = {}
    for mode in ("none", "blend"):
        res = run_episode(ForceTraceEnv(max_steps=40), Planner(), seed=0,
                          execution=ExecutionConfig(handoff=mode))
        ex[mode] = res.execution
    # whole chunks: 10 mm extra at every boundary, i.e. a jump of 10 mm in and out
    assert ex["none"]["boundary_jump_mm"] == pytest.approx(10.0, abs=1e-3)
    assert ex["none"]["within_jump_mm"] < 5.0 and ex["none"]["max_jump_mm"] == pytest.approx(10.0, abs=1e-3)
    assert ex["blend"]["max_jump_mm"] == pytest.approx(2.0, abs=1e-3)   # 10 mm / (4 + 1)


def test_none_is_the_whole_chunk_execution_of_before():
    """execution=None, ExecutionConfig() and a disabled guard give the same episode, whose
    actions are the agent's chunks executed whole (with latency: held, then skipped)."""
    from forcediff.guard import GuardConfig

    runs = [run_episode(ForceTraceEnv(max_steps=16), CountingAgent(chunk=8), seed=0, latency_steps=2, **kw)
            for kw in ({}, {"execution": ExecutionConfig()}, {"guard": GuardConfig(enabled=False)})]
    for r in runs[1:]:
        for k, v in runs[0].traces.items():
            np.testing.assert_array_equal(v, r.traces[k])
    x = runs[0].traces["action"][:, 0] * 1000
    np.testing.assert_allclose(x, [1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 11, 12, 13, 14, 15, 16], atol=1e-4)
    np.testing.assert_array_equal(np.flatnonzero(runs[0].traces["chunk_start"]), [0, 10])


def test_blend_with_latency_joins_chunks_late_and_skips_past_actions():
    agent = Planner()
    res = run_episode(ForceTraceEnv(max_steps=12), agent, seed=0, latency_steps=2,
                      execution=ExecutionConfig(handoff="blend", blend_steps=2))
    # requested when 2 + 2 actions remain: at 4 (joins at 6 without its 2 past actions, the plan
    # then covers 6 .. 11), again at 8 (joins at 10)
    assert [s for _, s in agent.log] == [0, 4, 8]
    np.testing.assert_array_equal(np.flatnonzero(res.traces["chunk_start"]), [0, 6, 10])
    np.testing.assert_allclose(res.traces["action"][:6, 0], chunk(0, 0.001)[:6, 0])


def test_lockstep_batched_path_gives_every_episode_its_single_run():
    cfg = ExecutionConfig(handoff="blend", blend_steps=3)
    single = [run_episode(ForceTraceEnv(max_steps=14), Planner(), seed=s, execution=cfg) for s in (0, 1)]
    done = []
    queue = [0, 1]

    def next_episode(slot):
        return LockstepEpisode(Planner(), queue.pop(0), done.append,
                               {"max_steps": 14, "execution": cfg}) if queue else None

    assert run_lockstep([ForceTraceEnv(max_steps=14), ForceTraceEnv(max_steps=14)], next_episode) == 2
    for r in done:
        np.testing.assert_array_equal(r.traces["action"], single[r.seed].traces["action"])


def test_records_and_summaries_carry_the_jumps():
    res = [run_episode(ForceTraceEnv(max_steps=30), Planner(), seed=s, execution=ExecutionConfig(handoff=m))
           for s, m in ((0, "none"), (1, "none"))]
    recs = [EpisodeRecord.from_result(r, "p", i) for i, r in enumerate(res)]
    assert recs[0].meta["boundary_jump_mm"] == pytest.approx(10.0, abs=1e-3)
    assert recs[0].meta["handoff"] == "none"
    s = summarize(recs)
    assert s["boundary_jump_mm"] == pytest.approx(10.0, abs=1e-3)
    assert s["chunks"] == 8 and s["handoff"] == "none"
    assert "guard_active_steps" not in s


def test_async_agent_joins_chunks_through_the_same_plans():
    """On the robot's overlapped agent (real threads and timing): chunks that agree on every
    step give exactly that trajectory whatever their latency; blend requests ahead."""
    from test_hardware_async import ClockEnv, SlowChunker

    from forcediff.hardware.async_agent import AsyncChunkAgent

    for mode in ("blend", "ensemble"):
        inner = SlowChunker(0.03)
        agent = AsyncChunkAgent(inner, execution=ExecutionConfig(handoff=mode, ensemble_every=2))
        env = ClockEnv(dt=0.02)
        res = run_episode(env, agent, seed=0, max_steps=30, record=False)
        agent.close()
        np.testing.assert_allclose([a for _, a in env.executed], np.arange(30), atol=1e-5)
        assert res.n_steps == 30 and len(agent.chunk_starts) >= 4 and inner.calls >= 30 / 8 + 1
        # the episode's chunk boundaries are the agent's, not every single-action call
        np.testing.assert_array_equal(np.flatnonzero(res.traces["chunk_start"]), agent.chunk_starts)
        assert res.execution["handoff"] == mode and res.execution["chunks"] == len(agent.chunk_starts)
