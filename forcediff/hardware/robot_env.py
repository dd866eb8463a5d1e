"""The real robot behind the simulator's interface: ``reset(seed)`` / ``step(action8)``.

:class:`RealCabinetEnv` composes a :class:`~forcediff.hardware.flexiv.FlexivArm` (pose,
wrench, valve), :class:`~forcediff.hardware.devices.TactileArrays`, a
:class:`~forcediff.hardware.devices.SuctionUnit` (line pressure; valve when it is on serial)
and a :class:`~forcediff.hardware.camera.Camera`. Like ``CabinetEnv`` it owns the episode's
:class:`~forcediff.safety.ImpulseMonitor` and reports ``info["outcome"]``,
``info["impulse"]``, ``info["success_time"]`` and ``info["sim_time"]`` (episode time, s).

Timing: ``step`` sends the action, waits for the next 10 Hz tick and then reads every
sensor, so ``obs[t+1]`` is what the world looks like one control period after ``action[t]``
was sent. Missed ticks are counted in ``info["late_ticks"]``.

Outcomes: excessive force (the monitor's I_net or I_peak limit, the arm stopped at once),
fault (a wrench, tactile or pressure reading that is NaN/inf or physically impossible, the
arm stopped at once), timeout (120 s), or success. An action with a NaN/inf component (the
suction command included) is refused: the arm is stopped and ``ValueError`` raised.

Success cannot be sensed on hardware (the target must rest in
the goal region); when the suction releases with the TCP at home the ``confirm`` callback
asks the operator (operator window keys or the terminal) and the release time is the
success time, as in simulation. An operator can also end an episode via :meth:`request_end`.
On any exception or Ctrl-C inside ``step`` the arm is stopped before the error propagates.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from forcediff.safety import EpisodeJudge, Outcome
from forcediff.schema import (
    ACTION_GRIPPER,
    ACTION_POS,
    ACTION_QUAT,
    CONTROL_DT,
    CONTROL_HZ,
    EPISODE_TIMEOUT_S,
    GRASP_PRESSURE_KPA,
    OBS_FIELDS,
    suction_command,
)
from forcediff.task import HOME_POSE, at_home


def terminal_confirm(question: str) -> bool:
    """Ask the operator on the terminal (y/n)."""
    while True:
        ans = input(f"{question} [y/n] ").strip().lower()
        if ans in ("y", "yes", "n", "no"):
            return ans.startswith("y")


class RealCabinetEnv:
    """Gymnasium-style environment on the real arm (not registered with gymnasium: it needs
    connected devices).

    Args:
        arm: a connected FlexivArm.
        tactile: TactileArrays.
        suction: SuctionUnit (pressure; valve too if ``valve_on_serial``).
        camera: Camera (started).
        confirm: ``confirm(question) -> bool`` for operator-confirmed success; None never asks
            (episodes then end by force, timeout or :meth:`request_end`).
        timeout_s: episode timeout, s.
        home_timeout_s: ``reset`` waits this long for the arm to reach HOME_POSE.
        clock, sleep: time source and sleep (tests pass a fake clock).
        scene_prompt: ``scene_prompt(seed)`` called in ``reset`` before the episode starts
            (show the operator the scene to build); None skips.
    """

    metadata = {"render_fps": CONTROL_HZ}
    source = "real"

    def __init__(self, arm, tactile, suction, camera, confirm: Callable[[str], bool] | None = None,
                 timeout_s: float = EPISODE_TIMEOUT_S, home_timeout_s: float = 20.0,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 scene_prompt: Callable[[int | None], None] | None = None):
        self.arm, self.tactile, self.suction, self.camera = arm, tactile, suction, camera
        self.confirm = confirm
        self.timeout_s = float(timeout_s)
        self.home_timeout_s = float(home_timeout_s)
        self.clock, self.sleep = clock, sleep
        self.scene_prompt = scene_prompt
        self.judge = EpisodeJudge(fs=CONTROL_HZ)
        self.monitor = self.judge.monitor
        self.unwrapped = self
        self._end_request: str | None = None
        self._t = 0
        self._next_tick = 0.0
        self._suction_cmd = False
        self._success_time: float | None = None
        self.late_ticks = 0

    @property
    def _outcome(self) -> Outcome:
        return self.judge.outcome

    # ------------------------------------------------------------------ helpers
    def _set_valve(self, on: bool) -> None:
        on = suction_command(on)
        self._suction_cmd = on
        self.arm.set_valve(on)
        self.suction.set_valve(on)

    def _observe(self) -> dict[str, np.ndarray]:
        pose, wrench = self.arm.read()
        obs = {"camera": self.camera.read(), "tactile": self.tactile.read(),
               "wrench": wrench, "tcp_pose": pose,
               "pressure": np.array([self.suction.read_kpa()], dtype=np.float32)}
        for k, f in OBS_FIELDS.items():
            obs[k] = np.asarray(obs[k], dtype=f.dtype)
            if obs[k].shape != f.shape:
                raise ValueError(f"real robot observation '{k}' has shape {obs[k].shape}, schema {f.shape}")
        return obs

    def _info(self, status) -> dict[str, Any]:
        return {"outcome": self._outcome.value, "impulse": status, "success_time": self._success_time,
                "sim_time": self._t * CONTROL_DT, "privileged": {}, "late_ticks": self.late_ticks,
                "stop_reason": self.arm.stop_reason if self.arm.stopped else None}

    def request_end(self, outcome: str = Outcome.TIMEOUT.value) -> None:
        """Operator ends the episode at the next step with ``outcome`` ('success', 'timeout')."""
        self._end_request = Outcome(outcome).value

    # ------------------------------------------------------------------ env api
    def reset(self, seed: int | None = None, options=None):
        if self.scene_prompt is not None:
            self.scene_prompt(seed)
        if self.arm.stopped:
            self.arm.connect()
        self._set_valve(False)
        t_end = self.clock() + self.home_timeout_s
        while True:
            self.arm.command(HOME_POSE)
            pose, _ = self.arm.read()
            if at_home(pose) and np.linalg.norm(pose[:3] - HOME_POSE[:3]) < 0.005:
                break
            if self.clock() > t_end:
                self.arm.stop("could not reach home")
                raise RuntimeError(f"arm did not reach HOME_POSE within {self.home_timeout_s} s "
                                   f"(at {np.round(pose, 3)})")
            self.sleep(CONTROL_DT)
        self._t, self._success_time = 0, None
        self._end_request, self.late_ticks = None, 0
        obs = self._observe()
        status = self.judge.start(obs)
        if status.fault is not None:  # never start an episode on an impossible reading
            self.arm.stop(f"sensor fault: {status.fault}")
        self._next_tick = self.clock() + CONTROL_DT
        return obs, self._info(status)

    def step(self, action):
        try:
            return self._step(np.asarray(action, dtype=np.float64))
        except BaseException as e:
            self.arm.stop("Ctrl-C" if isinstance(e, KeyboardInterrupt) else f"exception: {e!r}")
            raise

    def _step(self, action: np.ndarray):
        if action.shape != (8,):
            raise ValueError(f"action must have shape (8,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN/inf: {action}; refused (the arm is stopped)")
        was_holding = self._suction_cmd
        suction_on = suction_command(action[ACTION_GRIPPER])
        pose_cmd = np.concatenate([action[ACTION_POS], action[ACTION_QUAT]])
        self.arm.command(pose_cmd)
        self._set_valve(suction_on)
        now = self.clock()
        if now > self._next_tick:
            self.late_ticks += 1
            self._next_tick = now
        else:
            self.sleep(self._next_tick - now)
        self._next_tick += CONTROL_DT
        self._t += 1
        obs = self._observe()
        status = self.judge.measure(obs)
        fault = status.fault is not None
        if fault:
            self.arm.stop(f"sensor fault: {status.fault}")
        elif status.exceeded:
            self.arm.stop(f"excessive force ({status.limit})")
        released_at_home = was_holding and not self._suction_cmd and at_home(obs["tcp_pose"])
        succeeded = False
        if self._end_request == Outcome.SUCCESS.value:
            succeeded = True
        elif released_at_home and self.confirm is not None and not status.exceeded and not fault:
            held = float(obs["pressure"][0]) < GRASP_PRESSURE_KPA
            succeeded = self.confirm("target released at home" + (" (pressure still low)" if held else "")
                                     + ": is it resting in the goal region?")
        if succeeded and self._success_time is None:
            self._success_time = self._t * CONTROL_DT
        elapsed = self._t * CONTROL_DT
        timeout = self.timeout_s if self._end_request != Outcome.TIMEOUT.value else 0.0
        terminated, truncated = self.judge.judge(status, succeeded, elapsed, timeout)
        return obs, 0.0, terminated, truncated, self._info(status)

    def close(self) -> None:
        self.arm.stop("closed")
