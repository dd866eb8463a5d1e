"""The Flexiv adapter against the flexivrdk stand-in, and the stand-in against the record of
the real flexivrdk 1.9.x wheel (``forcediff/hardware/_flexivrdk_api.json``)."""

from __future__ import annotations

import inspect
import json
import os
import time
import tty
from pathlib import Path

import numpy as np
import pytest

import forcediff.hardware._flexivrdk_standin as rdk
from forcediff.hardware.devices import SuctionUnit, TactileArrays
from forcediff.hardware.emulator import DeviceEmulator
from forcediff.hardware.flexiv import (
    RDK_API_USED,
    ArmLimits,
    FlexivArm,
    RobotConnectionError,
    RobotFaultError,
)
from forcediff.hardware.frames import DEFAULT_R_RDKTCP_TCP, RdkFrames, make_transform, rdk_pose_to_matrix
from forcediff.hardware.robot_env import RealCabinetEnv
from forcediff.hardware.serial_reader import SerialReader
from forcediff.rollout import run_episode
from forcediff.safety import Outcome
from forcediff.schema import CONTROL_DT, make_action
from forcediff.task import HOME_POSE

RECORD = json.loads((Path(rdk.__file__).parent / "_flexivrdk_api.json").read_text())
SN = "Rizon4-SIM001"


# ---------------------------------------------------------------------------------- record
def _standin_signature(fn) -> list[list]:
    out = []
    for p in list(inspect.signature(fn).parameters.values())[1:]:  # drop self
        out.append([p.name, None if p.default is inspect.Parameter.empty else {"value": p.default}])
    return out


def _standin_api() -> dict:
    api = {}
    for name, cls in vars(rdk).items():
        if not inspect.isclass(cls) or name.startswith("_") or cls.__module__ != rdk.__name__:
            continue
        methods, props, attrs = {}, [], []
        for klass in reversed([k for k in cls.__mro__ if k is not object]):
            for m, v in vars(klass).items():
                if m.startswith("_") and m != "__init__":
                    continue
                if isinstance(v, property):
                    props.append(m)
                elif inspect.isfunction(v):
                    methods[m] = _standin_signature(v)
                elif isinstance(v, rdk._Enum):
                    attrs.append(m)
        api[name] = {"methods": methods, "properties": props, "class_attributes": attrs}
    return api


def test_record_comes_from_the_real_1_9_wheel():
    w = RECORD["wheel"]
    assert w["filename"].startswith("flexivrdk-1.9.") and w["filename"].endswith(".whl")
    assert w["version"].startswith("1.9.") and len(w["sha256"]) == 64
    assert RECORD["source"] in ("import", "stub")
    # facts the adapter relies on, as the real binding states them
    robot = RECORD["classes"]["Robot"]["methods"]
    assert robot["__init__"] == [[["robot_sn", None], ["network_interface_whitelist", {"value": []}],
                                  ["verbose", {"value": True}], ["lite", {"value": False}]]]
    assert [a[0] for a in robot["SendCartesianMotionForce"][0]] == [
        "pose", "wrench", "velocity", "max_linear_vel", "max_angular_vel", "max_linear_acc",
        "max_angular_acc"]
    assert {"tcp_pose", "ext_wrench_in_tcp"} <= set(RECORD["classes"]["RobotStates"]["properties"])
    assert "NRT_CARTESIAN_MOTION_FORCE" in RECORD["classes"]["Mode"]["class_attributes"]


def test_standin_names_and_argument_lists_match_the_real_binding():
    real = RECORD["classes"]
    for cls, api in _standin_api().items():
        assert cls in real, f"stand-in class {cls} does not exist in flexivrdk"
        for m, sig in api["methods"].items():
            assert m in real[cls]["methods"], f"{cls}.{m} is not a method of flexivrdk.{cls}"
            assert sig in real[cls]["methods"][m], (
                f"{cls}.{m}{sig} matches none of the real overloads {real[cls]['methods'][m]}")
        for p in api["properties"]:
            assert p in real[cls]["properties"], f"{cls}.{p} is not a property of flexivrdk.{cls}"
        for a in api["class_attributes"]:
            assert a in real[cls]["class_attributes"], f"{cls}.{a} is not an attribute of flexivrdk.{cls}"


def test_every_name_the_adapter_uses_exists_in_standin_and_record():
    standin = _standin_api()
    for cls, names in RDK_API_USED.items():
        real = RECORD["classes"][cls]
        for n in names:
            in_real = n in real["methods"] or n in real["properties"] or n in real["class_attributes"]
            mine = standin[cls]
            in_standin = n in mine["methods"] or n in mine["properties"] or n in mine["class_attributes"]
            assert in_real and in_standin, f"{cls}.{n}: real={in_real} stand-in={in_standin}"


# ---------------------------------------------------------------------------------- adapter
class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += max(0.0, dt)


@pytest.fixture
def clock():
    rdk.SIM.sim_reset()
    c = FakeClock()
    rdk.SIM.sim_clock = c
    yield c
    rdk.SIM.sim_reset()


FRAMES = RdkFrames(T_base_cabinet=make_transform(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]),
                                                 [0.1, 0.55, 0.0]),
                   T_rdktcp_tcp=make_transform(DEFAULT_R_RDKTCP_TCP, [0.0, 0.0, 0.1]))


def _arm(clock, **kw):
    return FlexivArm(SN, frames=FRAMES, valve_port=3, rdk=rdk, sleep=clock.sleep, **kw)


def test_connection_failure_names_the_serial_number(clock):
    with pytest.raises(RobotConnectionError, match="Rizon4-NOPE42.*Failed to establish connection"):
        FlexivArm("Rizon4-NOPE42", rdk=rdk).connect()


def test_connect_clears_fault_enables_and_selects_pure_motion_mode(clock):
    rdk.SIM.sim_fault_at = clock.t  # robot starts with a fault
    arm = _arm(clock).connect()
    calls = [c[0] for c in rdk.SIM.sim_log]
    assert calls == ["__init__", "ClearFault", "Enable", "SwitchMode", "SetForceControlAxis"]
    assert rdk.SIM.sim_log[3][1] == ("NRT_CARTESIAN_MOTION_FORCE",)
    assert rdk.SIM.sim_log[4][1] == ([False] * 6,)
    assert not arm.stopped


def test_uncleared_fault_is_a_clear_error(clock):
    rdk.SIM.sim_fault_at = clock.t
    rdk.SIM.sim_fault_clearable = False
    with pytest.raises(RobotConnectionError, match="Rizon4-SIM001.*could not be cleared"):
        _arm(clock).connect()


def test_command_sends_w_first_base_frame_pose_with_limits_and_clips_workspace(clock):
    arm = _arm(clock, limits=ArmLimits(max_linear_vel=0.1)).connect()
    target = np.array([0.2, 0.05, 0.08, 0, 0, np.sin(0.2), np.cos(0.2)])
    sent = arm.command(target)
    name, (pose, vmax) = rdk.SIM.sim_log[-1]
    assert name == "SendCartesianMotionForce" and vmax == 0.1
    np.testing.assert_allclose(pose, FRAMES.schema_to_rdk_pose(target))
    assert pose == sent
    T = rdk_pose_to_matrix(pose) @ FRAMES.T_rdktcp_tcp
    Tc = FRAMES.T_base_cabinet
    np.testing.assert_allclose(T[:3, 3], Tc[:3, :3] @ target[:3] + Tc[:3, 3])
    far = arm.command([5.0, 0.0, 0.08, 0, 0, 0, 1])  # outside the box -> clipped to x = 0.55
    np.testing.assert_allclose(FRAMES.rdk_to_schema_pose(far)[0], 0.55, atol=1e-6)
    clock.sleep(20.0)
    pose_now, wrench = arm.read()
    assert pose_now[0] == pytest.approx(0.55, abs=1e-5) and wrench.shape == (6,)


def test_valve_state_is_remembered_and_only_changes_are_sent(clock):
    arm = _arm(clock).connect()
    n0 = len(rdk.SIM.sim_log)
    arm.set_valve(True)
    arm.set_valve(True)
    arm.set_valve(False)
    sent = [c for c in rdk.SIM.sim_log[n0:] if c[0] == "SetDigitalOutputs"]
    assert [c[1][0] for c in sent] == [{3: True}, {3: False}]
    assert arm.valve_on is False


# ---------------------------------------------------------------------------------- episodes
class StaticCamera:
    def read(self):
        return np.full((128, 128, 3), 90, np.uint8)


@pytest.fixture
def sensors():
    master, slave = os.openpty()
    tty.setraw(slave)
    emu = DeviceEmulator(master, rate_hz=200.0, noise_n=0.05, pressure_tau_s=0.0).start()
    reader = SerialReader(os.ttyname(slave), timeout_s=1.0).start()
    tactile, suction = TactileArrays(reader), SuctionUnit(reader)
    tactile.wait_ready()
    suction.wait_ready()
    yield tactile, suction, emu
    emu.stop()
    reader.close()
    os.close(master)
    os.close(slave)


class RetrieveAgent:
    """Scripted: go in, suck, come back home, release."""

    name, version, n_obs_steps = "retrieve", "1", 1

    def __init__(self, suction=None):
        self.suction = suction

    def reset(self, seed):
        self.t = 0

    def act(self, obs, info):
        self.t += 1
        if self.t == 28 and self.suction is not None:
            # the env runs on a fake clock, the emulated board in real time: give the valve
            # command (sent at step 26) real time to reach the board and the pressure to fall
            deadline = time.monotonic() + 5.0
            while self.suction.read_kpa() > -30 and time.monotonic() < deadline:
                time.sleep(0.005)
        if self.t <= 30:
            return make_action([0.2, 0.0, 0.06], 0.0, self.t > 25)[None]
        if self.t <= 60:
            return make_action(HOME_POSE[:3], 0.0, True)[None]
        return make_action(HOME_POSE[:3], 0.0, False)[None]


def _env(clock, sensors, confirm=lambda q: True):
    tactile, suction, _ = sensors
    arm = _arm(clock).connect()
    return RealCabinetEnv(arm, tactile, suction, StaticCamera(), confirm=confirm, clock=clock,
                          sleep=clock.sleep), arm


def test_whole_episode_on_standin_records_and_operator_confirms_success(clock, sensors, tmp_path):
    from forcediff.data.replay_buffer import ReplayBuffer

    env, arm = _env(clock, sensors)
    buf = ReplayBuffer.create(tmp_path / "real.zarr")
    questions = []
    env.confirm = lambda q: questions.append(q) or True
    res = run_episode(env, RetrieveAgent(sensors[1]), seed=1_000_003, buffer=buf, max_steps=200)
    assert res.outcome == Outcome.SUCCESS and res.n_steps == 61
    assert res.success_time == pytest.approx(61 * CONTROL_DT)
    assert len(questions) == 1 and "released at home" in questions[0]
    assert buf.n_episodes == 1 and buf.episode_meta(0)["source"] == "real"
    ep = buf.get_episode(0)
    assert ep["tcp_pose"].shape == (61, 7) and ep["tactile"].shape == (61, 2, 49, 3)
    np.testing.assert_allclose(ep["tcp_pose"][-1, :3], HOME_POSE[:3], atol=0.01)
    assert ep["pressure"][40, 0] < -30 and ep["pressure"][5, 0] > -1  # valve on mid-episode
    assert rdk.SIM.sim_digital_outputs[3] is False


def test_fault_mid_episode_stops_the_arm_and_raises(clock, sensors):
    env, arm = _env(clock, sensors)
    env.reset(seed=0)
    rdk.SIM.sim_fault_at = clock.t + 1.05
    with pytest.raises(RobotFaultError, match="Rizon4-SIM001"):
        for _ in range(50):
            env.step(make_action([0.1, 0.0, 0.06], 0.0, False))
    assert arm.stopped and "fault" in arm.stop_reason


def test_excessive_force_ends_episode_and_stops_the_arm(clock, sensors):
    env, arm = _env(clock, sensors)
    # a wall in the cabinet at x = 0.15: beyond it the environment pushes back with 30 N
    def wrench(pose_rdk):
        T = rdk_pose_to_matrix(pose_rdk) @ FRAMES.T_rdktcp_tcp
        x_cab = (np.linalg.inv(FRAMES.T_base_cabinet) @ T)[0, 3]
        w = np.array([-30.0, 0, 0, 0, 0, 0]) if x_cab > 0.15 else np.zeros(6)
        return FRAMES.schema_to_rdk_wrench(w)
    rdk.SIM.sim_wrench_fn = wrench

    class Push:
        name, version, n_obs_steps = "push", "1", 1

        def reset(self, seed):
            pass

        def act(self, obs, info):
            return make_action([0.3, 0.0, 0.06], 0.0, False)[None]

    res = run_episode(env, Push(), seed=0, max_steps=300)
    assert res.outcome == Outcome.EXCESSIVE_FORCE and res.limit == "net"
    assert arm.stopped and "excessive force" in arm.stop_reason
    assert res.traces["f_net"][-1] == pytest.approx(30.0, abs=0.01)
    assert ("Stop", ()) in rdk.SIM.sim_log


# ---------------------------------------------------------------------------------- sensor faults
class Hold:
    name, version, n_obs_steps = "hold", "1", 1

    def reset(self, seed):
        pass

    def act(self, obs, info):
        return make_action([0.1, 0.0, 0.06], 0.0, False)[None]


def test_nan_wrench_is_a_fault_that_stops_the_arm_and_never_blinds_the_monitor(clock, sensors):
    """The issue's example on the emulated arm: a NaN wrench sample, then a 100 N push."""
    from forcediff.safety import ImpulseMonitor

    env, arm = _env(clock, sensors)
    n = {"reads": 0, "start": None}

    def wrench(pose_rdk):  # steps 1-2 clean, step 3 NaN, then the environment pushes with 100 N
        n["reads"] += 1
        k = n["reads"] - n["start"] if n["start"] is not None else 0
        fx = 0.0 if k <= 2 else (np.nan if k == 3 else -100.0)
        return FRAMES.schema_to_rdk_wrench(np.array([fx, 0, 0, 0, 0, 0]))

    class HoldFromNow(Hold):
        def act(self, obs, info):
            if n["start"] is None:
                n["start"] = n["reads"]  # reads after the reset observation are steps 1, 2, ...
            return super().act(obs, info)

    rdk.SIM.sim_wrench_fn = wrench
    res = run_episode(env, HoldFromNow(), seed=0, max_steps=50, record=False)
    assert res.outcome == Outcome.FAULT and res.n_steps == 3
    assert arm.stopped and arm.stop_reason.startswith("sensor fault: 'wrench'[0] is nan")
    assert ("Stop", ()) in rdk.SIM.sim_log
    # the same monitor fed on past the NaN catches the push on its 3rd sample, as without it
    m, tactile = ImpulseMonitor(), sensors[0]
    statuses = [m.update(arm.read()[1], tactile.read()) for _ in range(8)]
    assert [s.exceeded for s in statuses[:3]] == [False, False, True]
    assert statuses[0].fault is None and statuses[0].f_net_now == pytest.approx(100.0, abs=0.01)


def test_nan_suction_command_is_refused_and_the_valve_is_untouched(clock, sensors):
    env, arm = _env(clock, sensors)
    env.reset(seed=0)
    env.step(make_action([0.1, 0.0, 0.06], 0.0, True))  # valve on
    n_log = len(rdk.SIM.sim_log)
    bad = make_action([0.1, 0.0, 0.06], 0.0, True)
    bad[7] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    assert arm.stopped and rdk.SIM.sim_digital_outputs[3] is True
    assert not [c for c in rdk.SIM.sim_log[n_log:] if c[0] == "SetDigitalOutputs"]
    with pytest.raises(ValueError, match="suction command"):
        arm.set_valve(float("nan"))  # bool(NaN) is True: refused at the device too
    with pytest.raises(ValueError, match="suction command"):
        sensors[1].set_valve(float("nan"))


def test_dead_taxel_on_the_serial_board_is_a_fault(clock, sensors):
    """The emulated board sends a dead (NaN) taxel as the full-scale count, -32.768 N."""
    tactile, _, emu = sensors
    env, arm = _env(clock, sensors)
    env.reset(seed=0)
    dead = np.zeros((2, 49, 3))
    dead[1, 10, 2] = np.nan
    emu.forces_fn = lambda t: dead
    deadline = time.monotonic() + 5.0
    while tactile.read()[1, 10, 2] > -32 and time.monotonic() < deadline:
        time.sleep(0.005)
    _, _, terminated, _, info = env.step(make_action([0.1, 0.0, 0.06], 0.0, False))
    assert terminated and info["outcome"] == "fault"
    assert "'tactile'[1, 10, 2] = -32.768 N is outside the possible range" in arm.stop_reason
