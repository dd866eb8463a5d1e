"""Sensor readings that cannot be measurements: NaN/inf or beyond the schema's possible range
(``forcediff.schema.VALUE_RANGES``) from the wrench estimate, the tactile skins or the suction
pressure, in the simulator and on the (emulated) robot; and NaN suction commands.

*Refused cleanly*: the impulse monitor reports a fault (``ImpulseStatus.fault`` names the
sensor, the component and the value), the episode ends with ``Outcome.FAULT`` (a failure in
success rates, its own column in the tables), the arm stops; the monitor's windows stay
finite, so a real push right after the bad sample is still caught within its usual 3 samples
(one NaN used to blind it for the whole 0.8 s window: ``NaN >= limit`` is false). A NaN
suction command is refused before anything is sent (``NaN > 0.5`` switched the valve off,
``bool(NaN)`` would switch it on). *Data lost*: a bad reading that passed as a force, or a
push that went unseen.
"""

from __future__ import annotations

import numpy as np

from forcediff.safety import ImpulseMonitor, Outcome
from forcediff.schema import make_action

CLASS_NAME = "sensor faults"


def _tactile(norm=0.0):
    t = np.zeros((2, 49, 3), np.float32)
    t[0, 24] = [0.0, 0.6 * norm, -0.8 * norm]
    return t


def _wrench(fx=0.0, tz=0.0):
    return np.array([fx, 0, 0, 0, 0, tz], np.float32)


def _monitor_case(wrench=None, tactile=None, pressure=None):
    """One impossible sample, then a 100 N push: fault reported, push caught within the 3
    samples it takes from rest (sooner when the bad sample counted as the range's maximum)."""
    def run() -> str:
        m = ImpulseMonitor()
        s = m.update(_wrench() if wrench is None else wrench, _tactile() if tactile is None else tactile,
                     pressure)
        if s.fault is None or not np.isfinite([s.i_net, s.i_peak]).all():
            return "lost"
        hits = [m.update(_wrench(fx=-100.0), _tactile(), np.array([0.0], np.float32)).exceeded
                for _ in range(3)]
        return "fine" if hits[-1] else "lost"
    return run


def _sim_nan_wrench() -> str:
    """Real MuJoCo: the 4th reading's wrench estimate (step 3) comes out NaN."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    real, calls = env._observe, []

    def broken():  # the env's own measurement, with the 4th reading's wrench broken
        obs, true = real()
        calls.append(1)
        if len(calls) == 4:
            obs = {**obs, "wrench": obs["wrench"].copy()}
            obs["wrench"][2] = np.nan
        return obs, true

    env._observe = broken

    class Hold:
        name, version, n_obs_steps = "hold", "1", 1

        def reset(self, seed):
            pass

        def act(self, obs, info):
            return make_action([-0.10, 0.0, 0.06], 0.0, False)[None]

    try:
        res = run_episode(env, Hold(), seed=3, record=False)
    finally:
        env.close()
    return "fine" if res.outcome == Outcome.FAULT and res.n_steps == 3 else "lost"


def _sim_nan_suction() -> str:
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    env.reset(seed=0)
    a = make_action([-0.10, 0.0, 0.06], 0.0, True)
    a[7] = np.nan
    try:
        env.step(a)
    except ValueError:
        return "fine"
    finally:
        env.close()
    return "lost"


class _Robot:
    """The emulated robot: the flexivrdk stand-in arm, the serial board emulator over a pty."""

    def __enter__(self):
        import os
        import tty

        import forcediff.hardware._flexivrdk_standin as rdk
        from forcediff.hardware.devices import SuctionUnit, TactileArrays
        from forcediff.hardware.emulator import DeviceEmulator
        from forcediff.hardware.flexiv import FlexivArm
        from forcediff.hardware.frames import DEFAULT_R_RDKTCP_TCP, RdkFrames, make_transform
        from forcediff.hardware.robot_env import RealCabinetEnv
        from forcediff.hardware.serial_reader import SerialReader

        class Clock:
            t = 1000.0

            def __call__(self):
                return self.t

            def sleep(self, dt):
                self.t += max(0.0, dt)

        self.rdk, self.clock = rdk, Clock()
        rdk.SIM.sim_reset()
        rdk.SIM.sim_clock = self.clock
        self.frames = RdkFrames(T_base_cabinet=make_transform(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]),
                                                              [0.1, 0.55, 0.0]),
                                T_rdktcp_tcp=make_transform(DEFAULT_R_RDKTCP_TCP, [0.0, 0.0, 0.1]))
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.emu = DeviceEmulator(self.master, rate_hz=200.0, pressure_tau_s=0.0).start()
        self.reader = SerialReader(os.ttyname(self.slave), timeout_s=1.0).start()
        self.tactile, self.suction = TactileArrays(self.reader), SuctionUnit(self.reader)
        self.tactile.wait_ready()
        self.suction.wait_ready()
        self.arm = FlexivArm("Rizon4-SIM001", frames=self.frames, valve_port=3, rdk=rdk,
                             sleep=self.clock.sleep).connect()
        self.env = RealCabinetEnv(self.arm, self.tactile, self.suction, _Camera(), confirm=None,
                                  clock=self.clock, sleep=self.clock.sleep)
        return self

    def __exit__(self, *exc):
        import os

        self.emu.stop()
        self.reader.close()
        os.close(self.master)
        os.close(self.slave)
        self.rdk.SIM.sim_reset()


class _Camera:
    def read(self):
        return np.full((128, 128, 3), 90, np.uint8)


def _robot_wrench_case(value):
    """Emulated arm: one impossible wrench sample mid-episode -> fault, arm stopped."""
    def run() -> str:
        with _Robot() as r:
            r.env.reset(seed=0)
            n = []

            def wrench(pose):
                n.append(1)
                fx = value if len(n) == 3 else 0.0
                return r.frames.schema_to_rdk_wrench(np.array([fx, 0, 0, 0, 0, 0]))

            r.rdk.SIM.sim_wrench_fn = wrench
            steps, term = 0, False
            while not term and steps < 10:
                _, _, term, _, info = r.env.step(make_action([0.1, 0.0, 0.06], 0.0, False))
                steps += 1
            ok = (info["outcome"] == Outcome.FAULT.value and steps == 3 and r.arm.stopped
                  and "sensor fault" in r.arm.stop_reason)
            return "fine" if ok else "lost"
    return run


def _robot_dead_taxel() -> str:
    import time

    with _Robot() as r:
        r.env.reset(seed=0)
        dead = np.zeros((2, 49, 3))
        dead[0, 3, 1] = np.nan  # the board sends a dead channel as the full-scale count
        r.emu.forces_fn = lambda t: dead
        deadline = time.monotonic() + 5.0
        while r.tactile.read()[0, 3, 1] > -32 and time.monotonic() < deadline:
            time.sleep(0.005)
        _, _, term, _, info = r.env.step(make_action([0.1, 0.0, 0.06], 0.0, False))
        return "fine" if term and info["outcome"] == "fault" and r.arm.stopped else "lost"


def _robot_nan_suction() -> str:
    with _Robot() as r:
        r.env.reset(seed=0)
        r.env.step(make_action([0.1, 0.0, 0.06], 0.0, True))
        a = make_action([0.1, 0.0, 0.06], 0.0, True)
        a[7] = np.nan
        try:
            r.env.step(a)
        except ValueError:
            return "fine" if r.arm.stopped and r.rdk.SIM.sim_digital_outputs[3] is True else "lost"
        return "lost"


def cases():
    nan3 = np.full((2, 49, 3), np.nan, np.float32)
    return [
        ("NaN wrench force", _monitor_case(wrench=_wrench(fx=np.nan))),
        ("+inf wrench force", _monitor_case(wrench=_wrench(fx=np.inf))),
        ("1e9 N wrench force", _monitor_case(wrench=_wrench(fx=1e9))),
        ("NaN wrench torque", _monitor_case(wrench=_wrench(tz=np.nan))),
        ("all-NaN tactile", _monitor_case(tactile=nan3)),
        ("40 N taxel (beyond the skin)", _monitor_case(tactile=_tactile(40.0))),
        ("-inf taxel", _monitor_case(tactile=np.where(np.arange(3) == 2, -np.inf, 0.0)
                                     * np.ones((2, 49, 3)))),
        ("pressure below vacuum", _monitor_case(pressure=np.array([-150.0]))),
        ("NaN pressure", _monitor_case(pressure=np.array([np.nan]))),
        ("sim: NaN wrench period", _sim_nan_wrench),
        ("sim: NaN suction command", _sim_nan_suction),
        ("robot: NaN wrench sample", _robot_wrench_case(np.nan)),
        ("robot: 1e6 N wrench sample", _robot_wrench_case(1e6)),
        ("robot: dead taxel on the board", _robot_dead_taxel),
        ("robot: NaN suction command", _robot_nan_suction),
    ]
