"""The operator demonstrator (forcediff/operator): its perception, its rules on constructed
observations, its independence from the simulator (a replayed observation stream gives the
live episode's chunks), its configs and a short collection with it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from forcediff.operator.agent import CHUNK, TARGET_FACE_X, OperatorAgent
from forcediff.operator.perception import (
    MIN_RED_PIXELS,
    focal_px,
    force_portions,
    red_mask,
    see_target,
)
from forcediff.safety import F_NET, F_PEAK, WARNING_FRACTION
from forcediff.schema import CAMERA_SIZE, GRASP_PRESSURE_KPA, LEFT, RIGHT, make_action
from forcediff.tactile import excessive_force_image
from forcediff.task import HOME_POSE, train_seed

ROOT = Path(__file__).resolve().parents[1]
FLOOR = (222, 204, 173)
RED = (200, 20, 20)
DESK_ENV = {"sensor_noise": True, "n_obstacles": (16, 20),
            "physics": {"kp_lin": 1000.0, "damping_lin": 87.0}}


def image_with_red(cols: slice | None, rows: slice = slice(40, 90)) -> np.ndarray:
    img = np.empty((CAMERA_SIZE, CAMERA_SIZE, 3), np.uint8)
    img[:] = FLOOR
    img[:, :20] = (242, 204, 26)          # a yellow box: high red, but higher green
    if cols is not None:
        img[rows, cols] = RED
    return img


def observation(x=0.2, y=0.0, yaw=0.0, image=None, tactile=None, f_net=0.0, pressure=0.0,
                n=CHUNK) -> dict:
    """A constructed observation history (n identical frames, the schema's shapes)."""
    pose = make_action([x, y, HOME_POSE[2]], yaw, False)[:7]
    frame = {"camera": image if image is not None else image_with_red(None),
             "tactile": np.zeros((2, 49, 3), np.float32) if tactile is None else tactile,
             "wrench": np.array([-f_net, 0, 0, 0, 0, 0], np.float32),
             "tcp_pose": pose.astype(np.float32), "pressure": np.array([pressure], np.float32)}
    return {k: np.stack([v] * n) for k, v in frame.items()}


# ------------------------------------------------------------------------------ perception
def test_red_mask_finds_only_the_target_red():
    img = image_with_red(slice(70, 80))
    mask = red_mask(img)
    assert mask.sum() == 50 * 10 and mask[40:90, 70:80].all()
    with pytest.raises(ValueError, match="RGB"):
        red_mask(img[..., 0])


def test_see_target_bearing_range_and_edges():
    v = see_target(image_with_red(slice(20, 40)))
    assert v.visible and v.width_px == 20 and v.centre_u == 29.5
    assert v.bearing == pytest.approx(math.atan((63.5 - 29.5) / focal_px(CAMERA_SIZE)))
    assert v.bearing > 0                     # left of the image centre = +y
    assert v.range_m == pytest.approx(0.07 * focal_px(CAMERA_SIZE) / 20)
    assert not v.touches_left and not v.touches_right
    right = see_target(image_with_red(slice(100, CAMERA_SIZE)))
    assert right.bearing < 0 and right.touches_right and not right.touches_left
    assert not see_target(image_with_red(None)).visible
    few = image_with_red(slice(60, 61), rows=slice(0, MIN_RED_PIXELS - 1))
    assert not see_target(few).visible


def test_force_portions_warn_as_the_excessive_force_image_shows_red():
    for left, f_net, right in ((5.0, 0.0, 0.0), (4.7, 21.0, 0.0), (0.0, 10.0, 4.9), (1.0, 20.0, 1.0)):
        tactile = np.zeros((2, 49, 3), np.float32)
        tactile[LEFT, 10, 2], tactile[RIGHT, 3, 2] = -left, -right
        p = force_portions(tactile, np.array([f_net, 0, 0, 0, 0, 0]))
        assert (p.left, p.centre, p.right) == pytest.approx((left / F_PEAK, f_net / F_NET, right / F_PEAK))
        img = excessive_force_image(left, f_net, right)
        shown_red = [tuple(img[0, c]) == (255, 0, 0) for c in (0, 60, 119)]
        assert [p.warn_left, p.warn_centre, p.warn_right] == shown_red
    assert WARNING_FRACTION == 0.8


def test_task_knowledge_matches_the_simulator():
    from forcediff.operator import knowledge as k
    from forcediff.sim import mjcf, scene

    assert k.SHELF_WIDTH == scene.CABINET_WIDTH and k.SHELF_DEPTH == scene.CABINET_DEPTH
    assert k.CELL_WIDTH == scene.CELL_WIDTH
    rows = {r for _, r in scene.TARGET_CELLS}
    assert rows == {scene.GRID_ROWS - 1} and k.TARGET_ROW_X == pytest.approx(scene.cell_center(2, 6)[0])
    lanes = sorted(scene.cell_center(c, r)[1] for c, r in scene.TARGET_CELLS)
    assert sorted(k.TARGET_LANES) == pytest.approx(lanes)
    assert k.CAMERA_FOVY_DEG == mjcf.CAMERA_FOVY_DEG and k.CAMERA_BEHIND_TCP == -mjcf.CAMERA_POS[0]
    assert mjcf.CAMERA_POS[1] == 0.0


# ------------------------------------------------------------------------------ the rules
def act_once(agent: OperatorAgent, obs: dict) -> tuple[str, np.ndarray]:
    chunk = agent.act(obs, {})
    assert chunk.shape == (CHUNK, 8) and np.isfinite(chunk).all()
    return agent.log[-1], chunk


def test_target_visible_left_steers_left():
    agent = OperatorAgent()
    agent.reset(train_seed(1))                       # odd seed: the initial side would be -y
    rule, chunk = act_once(agent, observation(x=0.2, y=0.0, image=image_with_red(slice(25, 35))))
    assert rule == "steer" and agent.target_y > 0.05
    assert chunk[-1, 1] > 0.0                        # moves left (+y) ...
    from forcediff.schema import quat_to_yaw
    assert quat_to_yaw(chunk[-1, 3:7]) > 0.0         # ... and turns the camera toward it
    assert chunk[-1, 0] > 0.2 and chunk[:, 7].max() == 0.0


def test_initial_direction_without_the_target_alternates_by_seed():
    for seed, sign in ((train_seed(4), 1.0), (train_seed(7), -1.0)):
        agent = OperatorAgent()
        agent.reset(seed)
        rule, chunk = act_once(agent, observation(x=HOME_POSE[0], y=0.0))
        assert rule == "search" and np.sign(chunk[-1, 1]) == sign


def test_left_portion_warning_moves_right_and_back():
    tactile = np.zeros((2, 49, 3), np.float32)
    tactile[LEFT, 24, 2] = -(WARNING_FRACTION * F_PEAK + 0.3)
    agent = OperatorAgent()
    rule, chunk = act_once(agent, observation(x=0.3, y=0.0, tactile=tactile))
    assert rule == "react"
    assert chunk[-1, 0] < 0.3 - 0.01 and chunk[-1, 1] < -0.01     # back and to the right (-y)
    tactile[:] = 0.0
    tactile[RIGHT, 24, 2] = -(WARNING_FRACTION * F_PEAK + 0.3)
    rule, chunk = act_once(OperatorAgent(), observation(x=0.3, y=0.0, tactile=tactile))
    assert rule == "react" and chunk[-1, 0] < 0.29 and chunk[-1, 1] > 0.01
    rule, chunk = act_once(OperatorAgent(), observation(x=0.3, y=0.0, f_net=0.85 * F_NET))
    assert rule == "react" and chunk[-1, 0] < 0.3 - 0.015        # net force: back off


def test_pushes_ease_off_above_ease_load():
    """At half of F_net the default operator halves its push; with ease_load 0.8 it pushes at
    its full step until the warning shows."""
    obs = observation(x=0.2, y=0.0, image=image_with_red(slice(54, 74)), f_net=0.5 * F_NET)
    free = 0.05 * CHUNK * 0.1                              # 5 cm/s for one chunk
    advance = {}
    for ease in (0.3, 0.8):
        rule, chunk = act_once(OperatorAgent(ease_load=ease, snake_m=0.0), obs)
        assert rule == "steer"
        advance[ease] = float(np.hypot(chunk[-1, 0] - 0.2, chunk[-1, 1]))
    assert advance[0.3] == pytest.approx(0.5 * free, abs=1e-5)
    assert advance[0.8] == pytest.approx(free, abs=1e-5)


def test_blocked_sweeps_keep_their_lead_up_to_sweep_lead_m():
    """An obstacle in front of the target (red above the cup's view, pressed at 40 % of F_net)
    while the TCP stays put: each sweep goes 4 mm forward (``sweep_fwd_m`` halved at that load)
    and 7.5 mm aside, alternating, from the last sweep's command, so the command's lead grows by
    4 mm a chunk until ``sweep_lead_m`` caps it; the realignment back-off drops the lead. Nothing
    pressing: every sweep goes 4 mm forward from the TCP. The default (``sweep_lead_m`` 0, the
    paper arm's): every sweep from the TCP."""
    x = TARGET_FACE_X - 0.05
    obs = observation(x=x, y=0.0, image=image_with_red(slice(44, 84), rows=slice(20, 80)),
                      f_net=0.4 * F_NET)
    agent = OperatorAgent(sweep_lead_m=0.01, sweep_fwd_m=0.008)
    chunks = [act_once(agent, obs) for _ in range(6)]
    assert [r for r, _ in chunks] == ["acquire"] * 6
    assert all((c[:, 7] == 0.0).all() for _, c in chunks)          # suction off while sweeping
    first, second, third, fourth = (c for _, c in chunks[:4])
    np.testing.assert_allclose(first[0, :2], [x + 0.001, -0.0075 / 4], atol=1e-6)  # from the TCP
    np.testing.assert_allclose(first[-1, :2], [x + 0.004, -0.0075], atol=1e-6)
    np.testing.assert_allclose(second[-1, :2], [x + 0.008, 0.0], atol=1e-6)      # the lead grows
    np.testing.assert_allclose(third[-1, :2], [x + 0.012, -0.0075], atol=1e-6)
    lead = np.array([0.012, -0.0075])
    start = x + 0.01 * lead[0] / np.linalg.norm(lead), 0.01 * lead[1] / np.linalg.norm(lead)
    np.testing.assert_allclose(fourth[-1, :2], [start[0] + 0.004, start[1] + 0.0075], atol=1e-6)
    back = chunks[5][1]                                  # 1.6 s without progress: back off 3 cm
    np.testing.assert_allclose(back[-1, :2], [x - 0.03, 0.0], atol=1e-6)
    rule, after = act_once(agent, obs)                   # and start again from the TCP
    assert rule == "acquire"
    np.testing.assert_allclose(after[-1, :2], [x + 0.004, 0.0075], atol=1e-6)
    free = OperatorAgent(sweep_lead_m=0.01, sweep_fwd_m=0.008)  # nothing pressing: 4 mm
    ends = [act_once(free, {**obs, "wrench": np.zeros_like(obs["wrench"])})[1][-1, :2]
            for _ in range(2)]
    np.testing.assert_allclose(ends, [[x + 0.004, -0.0075], [x + 0.004, 0.0075]], atol=1e-6)
    default = OperatorAgent()
    ends = [act_once(default, obs)[1][-1, :2] for _ in range(2)]
    np.testing.assert_allclose(ends, [[x + 0.002, -0.0075], [x + 0.002, 0.0075]], atol=1e-6)


def test_sealed_on_the_target_retracts_and_on_an_obstacle_lets_go():
    full_red = image_with_red(slice(0, CAMERA_SIZE), rows=slice(0, CAMERA_SIZE))
    sealed = GRASP_PRESSURE_KPA - 20.0
    agent = OperatorAgent()
    rule, chunk = act_once(agent, observation(x=0.46, y=0.0, image=full_red, pressure=sealed))
    assert rule == "carry" and chunk[-1, 0] < 0.46 - 0.01 and (chunk[:, 7] == 1.0).all()
    rule, chunk = act_once(OperatorAgent(), observation(x=0.46, y=0.0, pressure=sealed))
    assert rule == "let_go" and (chunk[:, 7] == 0.0).all() and chunk[-1, 0] < 0.46


def test_acquires_near_the_back_row_with_suction_and_centres_the_red():
    agent = OperatorAgent()
    x = TARGET_FACE_X - 0.05
    image = image_with_red(slice(10, 80), rows=slice(20, 128))
    rule, chunk = act_once(agent, observation(x=x, y=0.0, image=image))
    assert rule == "acquire" and (chunk[:, 7] == 1.0).all()
    assert chunk[-1, 1] > 0.0                        # red centred left of the image: shift left


def seen_pose(obs: dict, xy, yaw=0.0, box=False, pixels=400) -> dict:
    """``obs`` with a ``visible_objects`` key showing the target at ``xy`` (m), ``yaw``."""
    from forcediff.schema import PERCEPTION_FIELDS

    table = np.full(PERCEPTION_FIELDS["visible_objects"].shape, np.nan, np.float32)
    table[:, 0] = 0.0
    table[0] = (pixels, xy[0], xy[1], 0.06, yaw, 0.037 if box else 0.033, float(box))
    return {**obs, "visible_objects": np.stack([table] * len(obs["tcp_pose"]))}


def test_visible_pose_puts_a_can_axis_on_the_cup_line_where_pixels_look_centred():
    x = TARGET_FACE_X - 0.05
    image = image_with_red(slice(44, 84), rows=slice(20, 128))      # red centred in the view
    obs = observation(x=x, y=0.0, image=image)
    pixel_rule, pixel_chunk = act_once(OperatorAgent(), obs)
    assert pixel_rule == "acquire" and abs(pixel_chunk[-1, 1]) < 1e-6 and pixel_chunk[-1, 0] > x
    agent = OperatorAgent(visible_pose=True)
    assert agent.perception_keys == ("visible_objects",) and OperatorAgent().perception_keys == ()
    from forcediff.schema import quat_to_yaw

    rule, chunk = act_once(agent, seen_pose(obs, (x + 0.06, 0.008)))    # the can's axis 8 mm left
    assert rule == "acquire" and quat_to_yaw(chunk[-1, 3:7]) == pytest.approx(0.08)  # turns to it,
    left = 0.008 * math.cos(0.08) - 0.06 * math.sin(0.08)                 # 3.2 mm still off the line:
    assert chunk[-1, 1] == pytest.approx(0.5 * left, abs=1e-6)            # shifts by half of it ...
    assert chunk[-1, 0] == pytest.approx(x, abs=1e-6)                    # ... before advancing
    rule, chunk = act_once(OperatorAgent(visible_pose=True), seen_pose(obs, (x + 0.06, 0.0)))
    assert chunk[-1, 0] > x + 0.005 and abs(chunk[-1, 1]) < 1e-6          # on the axis: advances
    box = seen_pose(obs, (x + 0.06, -0.03), yaw=0.1, box=True)         # a box 3 cm right of the line
    rule, chunk = act_once(OperatorAgent(visible_pose=True), box)
    assert rule == "acquire" and quat_to_yaw(chunk[-1, 3:7]) == pytest.approx(-0.08)  # turns to it
    assert chunk[-1, 0] == pytest.approx(x, abs=1e-6)        # 25 mm off its middle: not yet centred
    few = seen_pose(obs, (x + 0.06, 0.008), pixels=5)                  # too few pixels: pixels only
    np.testing.assert_array_equal(act_once(OperatorAgent(visible_pose=True), few)[1], pixel_chunk)


def test_stall_reenters_through_the_opening():
    agent = OperatorAgent(stall_s=2.0)
    obs = observation(x=0.3, y=0.0)
    rules = [act_once(agent, obs)[0] for _ in range(8)]
    assert rules[:5] == ["search"] * 5 and rules[-1] == "reenter"
    assert agent.phase == "reenter"


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="stall_s"):
        OperatorAgent(stall_s=0)
    with pytest.raises(ValueError, match="snake_m"):
        OperatorAgent(snake_m=0.2)
    with pytest.raises(ValueError, match="ease_load"):
        OperatorAgent(ease_load=0.9)
    with pytest.raises(ValueError, match="sweep_lead_m"):
        OperatorAgent(sweep_lead_m=-0.01)


# ------------------------------------------------------------------------------ no env needed
class Recorder:
    """Keeps every observation an env returns (reset and steps); otherwise the env."""

    def __init__(self, env):
        self.env, self.stream = env, []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.stream.append(obs)
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.stream.append(out[0])
        return out

    def __getattr__(self, name):
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


@pytest.mark.parametrize("visible_pose", [False, True])
def test_replayed_observation_stream_gives_the_live_chunks(visible_pose):
    """The operator needs no environment: fed the recorded observation stream of a live
    episode (no env object, empty info) a fresh operator returns the same chunks; with
    ``visible_pose`` the stream holds the ``visible_objects`` key too."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv

    env = Recorder(CabinetEnv(**DESK_ENV))
    live = OperatorAgent(visible_pose=visible_pose)
    chunks = []
    act = live.act
    live.act = lambda h, info: chunks.append(act(h, info)) or chunks[-1]
    seed = train_seed(13)                            # reaches the target within 12 s
    r = run_episode(env, live, seed=seed, record=True, max_steps=120)
    env.close()
    assert r.n_steps == 120 and len(chunks) == 120 // CHUNK
    keys = ("camera", "tactile", "wrench", "tcp_pose", "pressure")
    keys += ("visible_objects",) if visible_pose else ()
    stream = {k: np.stack([o[k] for o in env.stream]) for k in keys}
    np.testing.assert_array_equal(stream["tcp_pose"][:-1], r.episode["tcp_pose"])
    replay, pixels = OperatorAgent(visible_pose=visible_pose), OperatorAgent()
    replay.reset(seed)
    pixels.reset(seed)
    differs = False
    for i, live_chunk in enumerate(chunks):
        t = i * CHUNK
        idx = [max(t - CHUNK + 1 + j, 0) for j in range(CHUNK)]
        history = {k: v[idx] for k, v in stream.items()}
        np.testing.assert_array_equal(replay.act(history, {}), live_chunk)
        differs |= not np.array_equal(pixels.act(history, {}), live_chunk)
    assert replay.log == live.log and set(live.log) >= {"steer", "acquire"}
    assert differs == visible_pose                   # the pose changed the last centimetres
    if visible_pose:
        with pytest.raises(KeyError, match="visible_objects"):
            OperatorAgent(visible_pose=True).act({k: v[:CHUNK] for k, v in stream.items()
                                                  if k != "visible_objects"}, {})


# ------------------------------------------------------------------------------ configs, collection
def test_agent_configs_build_with_no_arguments():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    op = instantiate(OmegaConf.load(ROOT / "conf/agent/operator.yaml"))
    assert isinstance(op, OperatorAgent) and op.n_obs_steps == CHUNK
    oracle = OmegaConf.load(ROOT / "conf/agent/oracle.yaml")
    assert oracle["_target_"] == "forcediff.sim.expert.ScriptedExpert"


@pytest.mark.parametrize("scale", ["desk", "paper"])
def test_operator_is_the_demonstrator_of_desk_and_paper_scale(scale):
    from conftest import compose_train_config
    from hydra.utils import instantiate

    from forcediff.workspace.config import register_configs

    register_configs()
    cfg = compose_train_config(["+ablation=wrench_tactile", f"scale={scale}"])
    assert cfg.task.agent["_target_"] == "forcediff.operator.agent.OperatorAgent"
    assert "operator" in cfg.task.dataset_path
    agent = instantiate(cfg.task.agent, env=None)
    assert isinstance(agent, OperatorAgent)
    leads = {"desk": (0.02, 0.02, 0.008), "paper": (0.01, 0.0, 0.004)}   # the arms: 1000 / 3000 N/m
    assert (agent.push_lead_m, agent.sweep_lead_m, agent.sweep_fwd_m) == leads[scale]


def test_short_collection_with_the_operator_discards_cleanly(tmp_path):
    """In the default simulator an operator attempt cut at 2.4 s times out: it is discarded,
    logged with its reason, and the cap ends the run with a clear error; nothing is kept."""
    from forcediff.collect import ATTEMPTS_LOG, CollectionError, collect_demos
    from forcediff.data.replay_buffer import ReplayBuffer

    out = tmp_path / "op.zarr"
    env = {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True, "max_episode_steps": 24}
    with pytest.raises(CollectionError, match="gave up after 2 attempts"):
        collect_demos(out, 1, env=env, agent={"_target_": "forcediff.operator.agent.OperatorAgent"},
                      workers=1, max_attempts=2, progress=False)
    rows = [json.loads(line) for line in (out / ATTEMPTS_LOG).read_text().splitlines()]
    assert [(r["seed"], r["kept"], r["reason"], r["agent"]) for r in rows] == [
        (train_seed(0), False, "timeout", "operator"), (train_seed(1), False, "timeout", "operator")]
    assert ReplayBuffer.open(out, mode="r").n_episodes == 0


@pytest.mark.slow
def test_full_operator_episode_at_desk_density_succeeds():
    from forcediff.rollout import run_episode
    from forcediff.safety import Outcome
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(**DESK_ENV)
    r = run_episode(env, OperatorAgent(), seed=train_seed(1), record=False)
    env.close()
    assert r.outcome == Outcome.SUCCESS, (r.outcome, r.sim_time)


def test_discard_reasons_name_the_limit():
    from types import SimpleNamespace

    from forcediff.collect import CollectionReport, discard_reason
    from forcediff.safety import Outcome

    peak = SimpleNamespace(outcome=Outcome.EXCESSIVE_FORCE, limit="peak")
    assert discard_reason(peak) == "excessive_force:peak"
    assert discard_reason(SimpleNamespace(outcome=Outcome.TIMEOUT, limit=None)) == "timeout"
    rep = CollectionReport(path=Path("d.zarr"), n_demos=4, added=3, discarded=1, attempts=4,
                           discarded_by_outcome={"excessive_force:net": 1})
    assert ("4 attempts, 3 successes (75 % of the judged attempts), 1 discarded "
            "(excessive_force:net: 1)") in rep.summary()
