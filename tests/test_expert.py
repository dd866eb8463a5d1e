"""Scripted expert: action interface, determinism, plan geometry against the simulator's own
seal test, failed reactions through analysis.reactions, and (slow) success on the first
evaluation scenes."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from forcediff.analysis.reactions import failed_reactions
from forcediff.rollout import Agent, run_episode
from forcediff.safety import Outcome
from forcediff.schema import ACTION_DIM, CONTROL_DT, quat_to_yaw
from forcediff.sim.expert_geometry import Path, corridor_cost, grasp_pose, insertion_lines
from forcediff.sim.expert_motion import search, try_grab
from forcediff.sim.expert_search import chunk_actions
from forcediff.task import eval_seed

SHORT_STEPS = 48
SHORT_PROBE_CHUNKS = 4
"""The short runs' line probes: 3 lines probed, each at most 4 chunks past its entry (the
default, 24, spends about 12 s of each run's first chunk simulating ahead). The probes still
run, state restored, before the first chunk; the full-length probes and what they choose are
the slow tests' (the line-probe test, the first eval scenes)."""


@pytest.fixture(scope="module")
def env():
    from forcediff.sim.env import CabinetEnv

    e = CabinetEnv(sensor_noise=True, camera=False)
    yield e
    e.close()


@pytest.fixture(scope="module")
def short_runs(env):
    """Two short episodes of the same seed (determinism) with the chunks the agent returned."""
    from forcediff.sim.expert import ScriptedExpert

    out = []
    for _ in range(2):
        agent = ScriptedExpert(env=env, probe_chunks=SHORT_PROBE_CHUNKS)
        chunks = []
        orig = agent.act

        def act(obs, info, _orig=orig, _chunks=chunks):
            c = _orig(obs, info)
            _chunks.append(np.array(c))
            return c

        agent.act = act
        r = run_episode(env, agent, seed=eval_seed(0), max_steps=SHORT_STEPS)
        out.append((r, chunks, agent))
    return out


def test_expert_is_an_agent(env):
    from forcediff.sim.expert import ScriptedExpert

    a = ScriptedExpert(env=env)
    assert isinstance(a, Agent)
    assert a.n_obs_steps == 1 and a.chunk == 8 and a.name and a.version


def test_expert_needs_env():
    from forcediff.sim.expert import ScriptedExpert

    a = ScriptedExpert()
    with pytest.raises(RuntimeError, match="env"):
        a.act({}, {"privileged": {}})


def test_actions_respect_interface(short_runs, env):
    r, chunks, agent = short_runs[0]
    assert r.n_steps == SHORT_STEPS
    assert agent.n_probes == 3 and agent.n_probe_evals > 0   # the first chunk probed its lines
    for c in chunks:
        assert c.shape == (8, ACTION_DIM) and c.dtype == np.float32
    a = r.traces["action"]
    q = a[:, 3:7]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(q[:, 0:2], 0.0)  # level roll and pitch
    assert set(np.unique(a[:, 7]).tolist()) <= {0.0, 1.0}  # binary suction
    assert np.all(q[:, 3] >= 0)  # canonical hemisphere (q . q_home >= 0)
    assert env.action_space.contains(a[0])
    # smooth: the commanded position moves at most 6 cm per 0.8 s chunk (7.5 mm per step)
    assert np.max(np.linalg.norm(np.diff(a[:, 0:3], axis=0), axis=1)) < 0.008


def test_episode_deterministic_given_seed(short_runs):
    (r1, c1, a1), (r2, c2, a2) = short_runs
    np.testing.assert_array_equal(r1.traces["action"], r2.traces["action"])
    np.testing.assert_array_equal(r1.traces["tcp_pos"], r2.traces["tcp_pos"])
    assert a1.trace == a2.trace


def test_bias_alternates_with_seed_parity():
    from forcediff.sim.expert import ScriptedExpert

    a = ScriptedExpert()
    a.reset(10)
    even = a.bias
    a.reset(11)
    assert even == 1 and a.bias == -1


def test_failed_reactions_use_the_one_definition(short_runs):
    """The study's per-scene count is analysis.reactions' on the rollout's traces."""
    import experiments.expert_study as study

    r, _, agent = short_runs[0]
    rep = failed_reactions(r.traces["f_net"], r.traces["f_peak"], r.traces["tcp_pos"])
    assert rep.judged == len(r.traces["f_net"]) - 8
    rows = [{"outcome": "timeout", "limit": "", "success_time": None, "failed_reactions": rep.count,
             "wall_time": 1.0, "grasped": False}]
    assert study.summarize(rows, 1.0)["failed_reactions_total"] == rep.count


@pytest.mark.parametrize("kind", ["red_large_can", "red_small_can", "red_tea_box"])
@pytest.mark.parametrize("approach", [0.0, math.radians(15.0), -math.radians(30.0)])
def test_grasp_pose_seals_by_the_simulators_test(env, kind, approach):
    """Put the TCP at the planned grasp pose: the suction model's own seal test must accept it."""
    from forcediff.sim.scene import Placement, Scene

    target = Placement(kind, (2, 6), 0.49, 0.0, 0.3 if "can" in kind else 0.0)
    env.reset(options={"scene": Scene(7, target, ())}, seed=7)
    m, d = env.model, env.data
    g = grasp_pose(kind, d.xpos[env.obj_body[0]], 0.0, approach)
    if "box" in kind:
        assert abs(g.yaw) <= math.radians(18.0) + 1e-9
    d.qpos[env.ee_qadr] = [g.x, g.y, d.qpos[env.ee_qadr[2]], g.yaw]
    mujoco.mj_forward(m, d)
    assert env.suction.find_seal(d) == 0
    # 2 cm further back the cup does not seal
    d.qpos[env.ee_qadr[0:2]] = g.back(0.02)
    mujoco.mj_forward(m, d)
    assert env.suction.find_seal(d) == -1


def test_path_distance_to_go():
    p = Path([(0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.3, 0.4, math.pi / 2)])
    assert p.length == pytest.approx(0.7)
    assert p.to_go((0.0, 0.0, 0.0)) == pytest.approx(0.7)
    assert p.to_go((0.3, 0.4, math.pi / 2)) == pytest.approx(0.0, abs=1e-12)
    s, lat = p.project((0.1, 0.05))
    assert s == pytest.approx(0.1) and lat == pytest.approx(0.05)
    np.testing.assert_allclose(p.at(0.5), [0.3, 0.2, math.pi / 4])


def test_chunk_actions_interpolate_linearly():
    a = chunk_actions(np.array([0.0, 0.0, 0.0]), np.array([0.08, -0.04, 0.4]), 0.06, True)
    assert a.shape == (8, 8)
    np.testing.assert_allclose(a[:, 0], 0.01 * np.arange(1, 9), atol=1e-7)
    np.testing.assert_allclose(a[-1, 1], -0.04, atol=1e-7)
    np.testing.assert_allclose(quat_to_yaw(a[:, 3:7]), 0.05 * np.arange(1, 9), atol=1e-6)
    assert np.all(a[:, 2] == np.float32(0.06)) and np.all(a[:, 7] == 1.0)


def test_corridor_cost_counts_blockers_and_walls():
    g = grasp_pose("red_large_can", np.array([0.49, 0.0, 0.06]), 0.0, 0.0)
    free = corridor_cost(g, np.zeros((0, 2)), np.zeros(0))
    assert free == 0.0
    # one can centred on the line at row 3: it must move r + plate half = 4.55 cm aside
    c = corridor_cost(g, np.array([[0.26, 0.0]]), np.array([0.033]))
    assert c == pytest.approx((0.033 + 0.0125) ** 2)
    # beside the line with 1 cm of clearance: nothing to push
    assert corridor_cost(g, np.array([[0.26, 0.056]]), np.array([0.033])) == 0.0
    # a steep line toward a target by the wall would hit the wall
    g_wall = grasp_pose("red_large_can", np.array([0.49, 0.15, 0.06]), 0.0, math.radians(-45))
    assert math.isinf(corridor_cost(g_wall, np.zeros((0, 2)), np.zeros(0)))
    lines = insertion_lines("red_large_can", np.array([0.49, 0.0, 0.06]), 0.0,
                            np.array([[0.26, 0.0]]), np.array([0.033]), bias=1)
    assert lines[0].cost <= lines[-1].cost and lines[0].cost < c


def test_drop_slots_lie_outside_the_shelf_clear_of_the_target_drop():
    """Pulled-out obstacles are put down outside the opening, clear of each other and of the
    target dropped at home (its footprint centred on HOME_POSE's x-y, ahead of the cup)."""
    from forcediff.sim.expert import DROP_SLOTS
    from forcediff.sim.expert_geometry import CUP_STANDOFF
    from forcediff.sim.objects import OBJECT_KINDS
    from forcediff.task import HOME_POSE

    r_obs = max(k.radius for k in OBJECT_KINDS.values() if k.role == "obstacle")
    r_tgt = max(k.radius for k in OBJECT_KINDS.values() if k.role == "target")
    boxes = []
    for x, y in DROP_SLOTS:
        cx = x + CUP_STANDOFF + r_obs  # the held object lies ahead of the cup
        assert cx + r_obs < 0.0  # outside the shelf (opening at x = 0)
        boxes.append((cx, y, r_obs))
    for a, b in [(i, j) for i in range(len(boxes)) for j in range(i + 1, len(boxes))]:
        (xa, ya, ra), (xb, yb, rb) = boxes[a], boxes[b]
        assert abs(xa - xb) >= ra + rb or abs(ya - yb) >= ra + rb
    for _, y, r in boxes:   # the target drops centred on HOME_POSE's y
        assert abs(y - HOME_POSE[1]) - r >= r_tgt + 0.02  # 2 cm beside the dropped target


def test_grab_seals_the_obstacle_in_front(env):
    """Stalled against a box: the expert's lookahead finds a suction motion that seals it
    (held object = that obstacle), and the seal is what the simulator then does."""
    from forcediff.sim.calibration import custom_scene, move_to
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.sim.objects import OBJECT_KINDS

    r = OBJECT_KINDS["yellow"].radius
    env.reset(seed=3, options={"scene": custom_scene([("red_tea_box", 0.49, 0.0),
                                                      ("yellow", 0.25, 0.004)])})
    trace = move_to(env, [0.25 - r - 0.006, 0.0, 0.06], suction=False, speed=0.05)
    obs, info = trace[-1]
    agent = ScriptedExpert(env=env)
    agent.reset(3)
    agent._priv = info["privileged"]
    agent.plan(info["privileged"])
    tcp = np.asarray(obs["tcp_pose"], dtype=np.float64)
    pose = np.array([tcp[0], tcp[1], quat_to_yaw(tcp[3:7])])
    agent.cmd = pose.copy()
    grab = try_grab(agent, env, pose, info["privileged"])
    assert grab is not None and grab.held == 1
    assert np.all(grab.actions[:, 7] == 1.0)
    for a in grab.actions:
        info = env.step(a)[4]
    assert info["privileged"]["held_object"] == "obj1"


def test_corridor_cost_caps_head_on_blockers_when_they_can_be_pulled_out():
    g = grasp_pose("red_large_can", np.array([0.49, 0.0, 0.06]), 0.0, 0.0)
    can = (np.array([[0.26, 0.0]]), np.array([0.033]))
    assert corridor_cost(g, *can, grab_cost=0.0004) == pytest.approx(0.0004)
    # a grazing blocker (centre 3 cm off the line) must still be pushed aside
    graze = (np.array([[0.26, 0.03]]), np.array([0.033]))
    assert corridor_cost(g, *graze, grab_cost=0.0004) == corridor_cost(g, *graze)


@pytest.mark.slow
@pytest.mark.parametrize("i", [0, 1])
def test_expert_retrieves_the_target_on_the_first_two_eval_scenes(env, i):
    """Full episodes: eval scenes 0 and 1 (the first of the range, not picked) end in success
    within 120 s and within every force limit, with no failed reaction. Slow (about 30 s
    each): the oracle is no longer the default demonstrator; its interface, determinism and
    planning geometry stay in the default suite."""
    from forcediff.analysis.reactions import count_failed_reactions
    from forcediff.sim.expert import ScriptedExpert

    r = run_episode(env, ScriptedExpert(env=env), seed=eval_seed(i), record=False)
    assert r.outcome == Outcome.SUCCESS, f"eval scene {i}: {r.outcome} {r.limit}"
    assert r.limit is None and r.success_time <= 120.0
    tr = r.traces
    assert count_failed_reactions(tr["f_net"], tr["f_peak"], tr["tcp_pos"]) == 0, i


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_expert_succeeds_on_first_eval_scenes(env):
    """The first evaluation scenes (not hand-picked): never over a force limit, and at least
    7 of 10 successes within 120 s (measured with expert 0.3: all but scene 7 succeed;
    87 % over 100 scenes, see docs/expert.md)."""
    from forcediff.sim.expert import ScriptedExpert

    agent = ScriptedExpert(env=env)
    outcomes = []
    for i in range(N_SLOW_SCENES):
        r = run_episode(env, agent, seed=eval_seed(i), record=False)
        assert r.outcome != Outcome.EXCESSIVE_FORCE, f"eval scene {i}: {r.limit}"
        outcomes.append(r.outcome)
    assert outcomes.count(Outcome.SUCCESS) >= 7, outcomes


N_SLOW_SCENES = 10


def test_empty_shelf_runs_at_the_top_of_the_speed_ladder():
    """Nothing in the way: the free advance runs at FAST_STEP per chunk and the held target
    is pulled back at the ladder's first rung (nothing drags, the seal holds), so the whole
    retrieval takes about the kinematic minimum."""
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import FAST_STEP, ScriptedExpert
    from forcediff.sim.expert_motion import RETRACT_LADDER

    empty = CabinetEnv(sensor_noise=True, camera=False, n_obstacles=(0, 0))
    try:
        agent = ScriptedExpert(env=empty)
        r = run_episode(empty, agent, seed=eval_seed(0), record=False)
    finally:
        empty.close()
    assert r.outcome == Outcome.SUCCESS and r.success_time < 30.0, (r.outcome, r.success_time)
    labels = [(phase, label, prog, to_go) for _, phase, label, prog, to_go, *_ in agent.trace]
    free = [lb for ph, lb, _, tg in labels if ph == "push" and tg > 0.12]
    assert free and free.count("advance_fast") >= len(free) - 1, free
    fast = [pg for _, lb, pg, _ in labels if lb == "advance_fast"]
    assert np.median(fast) == pytest.approx(FAST_STEP, rel=0.05), fast  # 4.74 cm measured
    pulls = [lb for ph, lb, _, _ in labels if ph == "retract"]
    top = f"advance_{round(1000 * RETRACT_LADDER[0])}mm"
    assert pulls and sum(lb in (top, "advance_out") for lb in pulls) >= 0.8 * len(pulls), pulls
    top_prog = [pg for _, lb, pg, _ in labels if lb == top]
    assert np.median(top_prog) == pytest.approx(RETRACT_LADDER[0], rel=0.05), top_prog


@pytest.mark.slow
def test_line_probe_restores_the_state_and_tells_reachable_from_walled_off(env):
    """A probe runs the expert's own search ahead on a copy: afterwards the physics, the
    expert's search state and its trace are exactly as before; on a free line it reaches
    the grasp; behind two rows of boxes packed wall to wall (they can only be shoved back
    onto the target) it stalls well short."""
    from forcediff.sim.calibration import custom_scene
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.sim.expert_probe import PROBE_REACHED, probe_path

    free = custom_scene([("red_large_can", 0.49, 0.0)])
    obs, info = env.reset(seed=4, options={"scene": free})
    agent = ScriptedExpert(env=env)
    agent.reset(4)
    agent.act({k: np.asarray(v)[None] for k, v in obs.items()}, info)  # plans, one chunk
    tcp = np.asarray(obs["tcp_pose"], dtype=np.float64)
    pose = np.array([tcp[0], tcp[1], quat_to_yaw(tcp[3:7])])
    before = (env.data.qpos.copy(), env.data.qvel.copy(), agent.cmd.copy(), agent.phase,
              len(agent.trace), agent.n_evals, agent.hist_net.copy())
    pr = probe_path(agent, env, pose, info["privileged"], agent.line.path(), 30)
    after = (env.data.qpos, env.data.qvel, agent.cmd, agent.phase, len(agent.trace),
             agent.n_evals, agent.hist_net)
    for b, a in zip(before, after):
        assert np.array_equal(b, a)
    assert pr.reached and pr.to_go <= PROBE_REACHED and pr.chunks > 5
    assert agent.n_probe_evals >= pr.chunks

    # two rows of five yellow boxes (7.6 cm each: wall to wall across the 38 cm shelf)
    wall = [("yellow", 0.30, y) for y in (-0.152, -0.076, 0.0, 0.076, 0.152)]
    wall += [("yellow", 0.38, y) for y in (-0.152, -0.076, 0.0, 0.076, 0.152)]
    obs, info = env.reset(seed=4, options={"scene": custom_scene([("red_large_can", 0.49, 0.0),
                                                                  *wall])})
    agent.reset(4)
    agent.act({k: np.asarray(v)[None] for k, v in obs.items()}, info)
    blocked = probe_path(agent, env, pose, info["privileged"], agent.line.path(), 30)
    assert not blocked.reached and blocked.to_go > 2 * PROBE_REACHED  # 7.8 cm measured


def test_home_dwell_holds_the_target_still_at_home_before_the_release():
    """``home_dwell_s``: at home the held target is kept still (suction on, HOME_POSE
    commanded) for whole chunks, then released; the episode still succeeds."""
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.task import HOME_POSE, at_home

    empty = CabinetEnv(sensor_noise=True, camera=False, n_obstacles=(0, 0))
    try:
        agent = ScriptedExpert(env=empty, home_dwell_s=1.6)
        assert agent.home_dwell_chunks == 2
        r = run_episode(empty, agent, seed=eval_seed(0))
    finally:
        empty.close()
    assert r.outcome == Outcome.SUCCESS, r.outcome
    times = {phase: t for t, phase in agent.events}
    assert [p for _, p in agent.events][-3:] == ["home", "settle", "release"]
    assert times["release"] - times["settle"] == pytest.approx(1.6, abs=1e-6)
    assert r.success_time == pytest.approx(times["release"], abs=0.11)
    step = round(times["settle"] / CONTROL_DT)
    dwell = r.episode["action"][step:step + 16]
    np.testing.assert_allclose(dwell[:, 0:3], np.repeat(HOME_POSE[None, 0:3], 16, axis=0))
    assert np.all(dwell[:, 7] == 1.0)                        # suction on while it dwells
    assert r.episode["action"][step + 16, 7] == 0.0          # ... then off
    assert all(at_home(p) for p in r.episode["tcp_pose"][step + 8:step + 16])
    with pytest.raises(ValueError, match="home_dwell_s"):
        ScriptedExpert(home_dwell_s=-1.0)


def test_home_lift_raises_the_target_over_the_dwell_and_releases_at_its_top():
    """``home_lift_m``: the dwell's commanded height rises linearly to HOME_POSE's + the lift
    at the dwell's last step, the release is commanded at that height, at home; success."""
    from forcediff.sim.env import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.task import HOME_POSE, at_home

    empty = CabinetEnv(sensor_noise=True, camera=False, n_obstacles=(0, 0))
    try:
        agent = ScriptedExpert(env=empty, home_dwell_s=1.6, home_lift_m=0.015)
        r = run_episode(empty, agent, seed=eval_seed(0))
    finally:
        empty.close()
    assert r.outcome == Outcome.SUCCESS, r.outcome
    step = round({phase: t for t, phase in agent.events}["settle"] / CONTROL_DT)
    act, tcp = r.episode["action"], r.episode["tcp_pose"]
    lift = HOME_POSE[2] + 0.015 * np.arange(1, 17) / 16
    np.testing.assert_allclose(act[step:step + 16, 2], lift, atol=1e-7)
    np.testing.assert_allclose(act[step:step + 16, 0:2], np.repeat(HOME_POSE[None, 0:2], 16, axis=0))
    assert np.all(act[step:step + 16, 7] == 1.0)
    release = act[step + 16]
    assert release[7] == 0.0 and release[2] == pytest.approx(HOME_POSE[2] + 0.015, abs=1e-7)
    assert tcp[step + 16, 2] > HOME_POSE[2] + 0.008 and at_home(tcp[step + 16])   # lifted, at home
    for bad in ({"home_lift_m": 0.03, "home_dwell_s": 1.6}, {"home_lift_m": -0.001, "home_dwell_s": 1.6},
                {"home_lift_m": 0.01}):
        with pytest.raises(ValueError, match="home_lift_m"):
            ScriptedExpert(**bad)


def test_expert_offers_the_interface_its_phases_use():
    """``PhaseExpert`` (what the phases may use) and ``ScriptedExpert`` agree: a fresh expert
    has every member, and every method takes the protocol's parameters with its defaults."""
    import inspect

    from forcediff.sim.expert import ScriptedExpert
    from forcediff.sim.expert_phases import PhaseExpert

    ex = ScriptedExpert()
    assert isinstance(ex, PhaseExpert)
    methods = [n for n, v in vars(PhaseExpert).items() if inspect.isfunction(v) and not n.startswith("_")]
    assert len(methods) == 14 and len(PhaseExpert.__annotations__) == 13
    for name in methods:
        want, got = (inspect.signature(getattr(cls, name)).parameters.values()
                     for cls in (PhaseExpert, ScriptedExpert))
        assert [(p.name, p.default) for p in want] == [(p.name, p.default) for p in got], name
    assert not any(n.startswith("_") for n in methods + list(PhaseExpert.__annotations__))


def _let_go_tick(held_obs: int):
    from forcediff.sim.expert_phases import Tick

    tcp = np.array([0.3, 0.0, 0.06, 0.0, 0.0, 0.0, 1.0])
    return Tick(env=None, priv={"target_held": False}, tcp=tcp, pose=np.array([0.3, 0.0, 0.0]),
                held_obs=held_obs)


@pytest.mark.parametrize("max_extract, release, expected", [(0, True, "let_go"), (0, False, "extract"),
                                                           (1, True, "extract")])
def test_sealed_obstacle_is_let_go_in_place_only_when_none_may_be_pulled_out(max_extract, release,
                                                                             expected):
    """``release_sealed``: an obstacle sealed while the extraction budget is used up is let
    go where it is (suction off, the TCP held), and pushing goes on once it has let go."""
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.sim.expert_phases import PHASES

    ex = ScriptedExpert(max_extract=max_extract, release_sealed=release)
    ex.phase, ex.cmd = "push", np.array([0.3, 0.0, 0.0])
    ex.path = Path([(0.2, 0.0, 0.0), (0.45, 0.0, 0.0)])
    ex.grasp = grasp_pose("red_tea_box", np.array([0.49, 0.0, 0.06]), 0.0, 0.0)
    assert PHASES["push"].step(ex, _let_go_tick(3)) is None
    assert ex.phase == expected
    if expected != "let_go":
        return
    for _ in range(2):   # held on until a chunk has passed and the obstacle has let go
        chunk = PHASES["let_go"].step(ex, _let_go_tick(3))
        assert chunk.shape == (8, ACTION_DIM) and np.all(chunk[:, 7] == 0.0)
        np.testing.assert_allclose(chunk[:, 0:2], 0.3 * np.r_[1.0, 0.0][None].repeat(8, 0), atol=1e-9)
    assert PHASES["let_go"].step(ex, _let_go_tick(-1)) is None and ex.phase == "push"


def test_lookahead_rejects_motions_that_seal_an_obstacle_that_may_not_be_pulled_out(env, monkeypatch):
    """In front of a box with the suction on, some search candidates seal it; with
    ``release_sealed`` and no extraction budget every such candidate is infeasible and the
    chosen motion does not seal it."""
    import forcediff.sim.expert_motion as motion_mod
    from forcediff.sim.calibration import custom_scene, move_to
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.sim.objects import OBJECT_KINDS

    r = OBJECT_KINDS["yellow"].radius
    env.reset(seed=3, options={"scene": custom_scene([("red_tea_box", 0.49, 0.0),
                                                      ("yellow", 0.25, 0.004)])})
    obs, info = move_to(env, [0.25 - r - 0.006, 0.0, 0.06], suction=False, speed=0.05)[-1]
    tcp = np.asarray(obs["tcp_pose"], dtype=np.float64)
    pose = np.array([tcp[0], tcp[1], quat_to_yaw(tcp[3:7])])
    seen = []
    real = motion_mod.evaluate
    monkeypatch.setattr(motion_mod, "evaluate", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1])
    chosen = {}
    for release in (False, True):
        agent = ScriptedExpert(env=env, max_extract=0, release_sealed=release)
        agent.reset(3)
        agent._priv = info["privileged"]
        agent.plan(info["privileged"])
        agent.cmd = pose.copy()
        seen.clear()
        chosen[release] = search(agent, env, pose, info["privileged"], True, None)
        sealing = [c for c in seen if c.held > 0]
        # without release_sealed some sealing motion is feasible; with it, none is
        assert any(c.feasible for c in sealing) != release, [(c.label, c.feasible) for c in sealing]
    assert chosen[True].held <= 0
