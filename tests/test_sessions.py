"""Teleop -> record on the simulator end to end (keyboard through pygame, SDL dummy driver),
force-limit discards on the stand-in arm, and deploy / real evaluation sessions (with a
stand-in policy in place of a trained checkpoint)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import forcediff.hardware._flexivrdk_standin as rdk  # noqa: E402
from forcediff.hardware.config import FlexivConfig  # noqa: E402
from forcediff.hardware.keyboard import KeyboardInput  # noqa: E402
from forcediff.schema import CONTROL_DT  # noqa: E402
from forcediff.sessions.config import (  # noqa: E402
    DeployConfig,
    RealEvalConfig,
    SimConfig,
    TeleopConfig,
    to_dataclass,
)
from forcediff.sessions.deploy import run_deploy  # noqa: E402
from forcediff.sessions.real_eval import run_real_eval  # noqa: E402
from forcediff.sessions.teleop import run_teleop  # noqa: E402


class ScriptedKeyboard(KeyboardInput):
    """Real KeyboardInput; before each poll, posts the pygame key events scheduled for it."""

    def __init__(self, schedule):
        super().__init__()
        self.schedule = schedule
        self.n = 0

    def poll(self):
        pg = self.pg
        for kind, key in self.schedule.get(self.n, []):
            pg.event.post(pg.event.Event(pg.KEYDOWN if kind == "down" else pg.KEYUP, key=key))
        self.n += 1
        return super().poll()


@pytest.fixture(scope="module")
def pg():
    import pygame

    return pygame


def test_teleop_records_keyboard_demo_on_sim_and_discards_on_escape(tmp_path, pg):
    schedule = {
        # attempt 1: move a little, then Esc -> discarded
        1: [("down", pg.K_w)], 4: [("down", pg.K_ESCAPE)],
        # attempt 2 (polls continue counting): W held 10 steps, suction on, Enter -> kept
        6: [("down", pg.K_w)], 16: [("up", pg.K_w), ("down", pg.K_g)], 20: [("down", pg.K_RETURN)],
    }
    cfg = TeleopConfig(robot="sim", input="keyboard", out=str(tmp_path / "demos.zarr"), n_demos=1,
                       keep="no_excessive_force", max_steps=60, max_attempts=2, view=True,
                       sim=SimConfig(sensor_noise=False, realtime=False))
    rep = run_teleop(cfg, device=ScriptedKeyboard(schedule))
    assert rep["attempts"] == 2 and rep["kept"] == 1
    assert [e["kept"] for e in rep["episodes"]] == [False, True]
    assert rep["episodes"][0]["discarded_by_operator"]

    from forcediff.data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.open(tmp_path / "demos.zarr")
    assert buf.n_episodes == 1
    meta = buf.episode_meta(0)
    assert meta["source"] == "sim" and meta["agent"] == "teleop" and meta["teleop_input"] == "keyboard"
    ep = buf.get_episode(0)
    T = len(ep["action"])
    assert T == 16  # polls 5..20 of attempt 2 (the action of the Enter poll is the last one)
    assert ep["camera"].shape == (T, 128, 128, 3) and ep["tactile"].shape == (T, 2, 49, 3)
    a = ep["action"]
    dx = np.diff(a[:, 0])
    # W held from the 2nd action of the episode for 10 polls: x grows by max_speed * dt each
    assert np.sum(np.isclose(dx, cfg.max_speed * CONTROL_DT, atol=1e-6)) == 10
    assert a[-1, 7] == 1.0 and a[0, 7] == 0.0
    np.testing.assert_allclose(a[:, 3:5], 0.0)  # level
    # the simulator followed the commanded x
    assert ep["tcp_pose"][-1, 0] > ep["tcp_pose"][0, 0] + 0.05


def test_teleop_episode_exceeding_force_limit_is_ended_and_discarded(tmp_path, monkeypatch):
    rdk.SIM.sim_reset()
    rdk.SIM.sim_wrench_fn = lambda pose: np.array([0, 0, 30.0, 0, 0, 0])  # 30 N > 26 N
    monkeypatch.setattr("builtins.input", lambda prompt="": "")
    try:
        cfg = TeleopConfig(robot="flexiv", input="keyboard", out=str(tmp_path / "real.zarr"), n_demos=1,
                           keep="no_excessive_force", max_steps=40, max_attempts=1, view=False,
                           flexiv=FlexivConfig(serial_number="Rizon4-SIM001", standin=True))
        rep = run_teleop(cfg, device=ScriptedKeyboard({}), confirm=lambda q: True)
    finally:
        rdk.SIM.sim_reset()
    ep = rep["episodes"][0]
    assert ep["outcome"] == "excessive_force" and not ep["kept"]
    # the reset observation and 6 steps give 7 samples of 30 N: mean over the 8-sample window
    # 7 x 30 / 8 = 26.25 N >= 26 N (as in the simulator, the reset sample counts)
    assert ep["n_steps"] == 6
    assert rep["n_episodes_in_buffer"] == 0


class ChunkPolicy:
    """Stand-in for a checkpoint's agent: moves the TCP 1 cm into the cabinet per step."""

    name, version, n_obs_steps = "stub", "1", 2

    def reset(self, seed):
        pass

    def act(self, obs, info):
        p = obs["tcp_pose"][-1]
        a = np.zeros((8, 8), np.float32)
        a[:, 0] = p[0] + 0.01 * np.arange(1, 9)
        a[:, 1:3] = p[1:3]
        a[:, 6] = 1.0
        return a


@pytest.fixture
def stub_policy(monkeypatch):
    import forcediff.workspace.evaluate as ev

    monkeypatch.setattr(ev, "policy_agent", lambda checkpoint, **kw: ChunkPolicy())
    monkeypatch.setattr(ev, "checkpoint_info", lambda ck: {
        "policy": os.path.basename(ck).split(".")[0], "checkpoint": ck,
        "modalities": {"wrench": True, "tactile": True}, "epoch": 1})


def test_deploy_on_sim_runs_overlapped_policy_and_writes_records(tmp_path, stub_policy):
    cfg = DeployConfig(checkpoint="wt.pt", robot="sim", scene=2, max_steps=24, out=str(tmp_path / "dep"),
                       sim=SimConfig(sensor_noise=False, realtime=False))
    rows = run_deploy(cfg)
    assert rows[0]["seed"] == 1_000_002 and rows[0]["n_steps"] == 24 and rows[0]["outcome"] == "timeout"
    assert (tmp_path / "dep" / "episodes" / "episode_2000.npz").exists()


def test_real_eval_runs_every_policy_on_the_same_scenes_in_eval_format(tmp_path, stub_policy, monkeypatch):
    monkeypatch.setattr("builtins.input", lambda prompt="": "")
    cfg = to_dataclass({"checkpoints": ["a.pt", "b.pt"], "robot": "flexiv", "out": str(tmp_path / "re"),
                        "n_scenes": 2, "max_steps": 3, "view": False, "confirm": "auto_yes", "overlap": False,
                        "flexiv": {"serial_number": "Rizon4-SIM001", "standin": True}}, RealEvalConfig)
    rdk.SIM.sim_reset()
    try:
        summaries = run_real_eval(cfg)
    finally:
        rdk.SIM.sim_reset()
    assert set(summaries) == {"a", "b"}
    from forcediff.analysis.records import read_records

    for name in ("a", "b"):
        recs = read_records(tmp_path / "re" / name)
        assert sorted(r.seed for r in recs) == [1_000_000, 1_000_001]
        assert all(r.outcome == "timeout" and r.meta["source"] == "flexiv" for r in recs)
    assert (tmp_path / "re" / "scenes" / "scene_1000001.png").exists()
    assert (tmp_path / "re" / "table.md").exists()
