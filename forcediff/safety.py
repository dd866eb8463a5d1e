"""Excessive-force safety: the paper's thresholds and the sliding-window impulse monitor.

F_net  = ‖wrench[0:3]‖ averaged over the previous δt_react (torques never count).
F_peak = max over all taxels of the triaxial force norm, averaged over the previous δt_react
         (max over taxels first, then the time average).
I = F · δt_react; an episode fails with excessive force when I_net ≥ 20.8 N·s or
I_peak ≥ 4.8 N·s. Samples before the first count as zero force.

Sensor faults: a wrench, tactile or pressure reading that is NaN/inf or outside the schema's
possible range (:data:`forcediff.schema.VALUE_RANGES`) is a *fault*, reported in
:attr:`ImpulseStatus.fault`; the environments end the episode with :attr:`Outcome.FAULT`
and stop the arm. The faulty sample enters the windows as its possible part (non-finite
components as 0, the rest clipped to the range), so the windowed forces stay finite and a
real push that follows is still caught as fast as ever (a NaN must never blind the monitor
for a whole window: ``NaN >= limit`` is false).
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

from forcediff.schema import (
    CONTROL_HZ,
    N_ACTION_STEPS,
    OBS_FIELDS,
    SENSOR_KEYS,
    VALUE_RANGES,
    SchemaError,
    value_problem,
)

F_NET: float = 26.0
"""Net force threshold on ‖F_wrench‖, N."""
F_PEAK: float = 6.0
"""Peak per-taxel force threshold, N."""
DT_REACT: float = N_ACTION_STEPS / CONTROL_HZ
"""δt_react = n_act / f_s = 0.8 s, a task constant (fixed even if the rate changes)."""
I_NET_LIMIT: float = F_NET * DT_REACT
"""20.8 N·s."""
I_PEAK_LIMIT: float = F_PEAK * DT_REACT
"""4.8 N·s."""
WARNING_FRACTION: float = 0.8
"""The operator's warning shows beyond this fraction of a force threshold."""
TACTILE_NOISE_FLOOR: float = 0.5
"""Smallest tactile signal change distinguishable from noise, N (paper §III.A)."""
WRENCH_NOISE_FLOOR: float = 3.3
"""Smallest wrench force change distinguishable from noise while moving, N."""


class Outcome(str, Enum):
    """Episode outcome; the string values are what records and summaries store."""

    SUCCESS = "success"
    TIMEOUT = "timeout"
    EXCESSIVE_FORCE = "excessive_force"
    FAULT = "fault"
    """A sensor reported an impossible value (NaN/inf or beyond its range); a failure."""
    RUNNING = "running"


def net_force(wrench) -> np.ndarray:
    """‖F‖ of (..., 6) wrenches (force part only), N."""
    return np.linalg.norm(np.asarray(wrench, dtype=np.float64)[..., 0:3], axis=-1)


def peak_taxel_force(tactile) -> np.ndarray:
    """Max over both arrays' taxels of the triaxial norm; (..., 2, 49, 3) -> (...), N."""
    t = np.asarray(tactile, dtype=np.float64)
    return np.linalg.norm(t, axis=-1).max(axis=(-1, -2))


@dataclass(frozen=True)
class ImpulseStatus:
    """One monitor update. Forces in N, impulses in N·s."""

    f_net: float
    f_peak: float
    i_net: float
    i_peak: float
    exceeded: bool
    limit: str | None
    """'net', 'peak' (or 'net+peak') when exceeded, else None."""
    warning: bool
    """Either averaged force ≥ warning_fraction x its threshold."""
    f_net_now: float
    """Instantaneous (this sample's) net force, N."""
    f_peak_now: float
    """Instantaneous peak taxel force, N."""
    fault: str | None = None
    """Why this sample's wrench, tactile or pressure reading is impossible, else None."""


def possible_part(key: str, values) -> np.ndarray:
    """``values`` of ``key`` with non-finite components replaced by 0 and the rest clipped to
    the key's possible range (what a faulty sample contributes to the monitor's windows)."""
    x = np.asarray(values, dtype=np.float64)
    lo, hi = VALUE_RANGES[key]
    return np.clip(np.where(np.isfinite(x), x, 0.0), lo, hi)


def sensor_fault(wrench, tactile, pressure=None) -> str | None:
    """The first impossible reading among wrench (6,), tactile (2, 49, 3) and pressure (1,)
    (pressure optional; the order of :data:`~forcediff.schema.SENSOR_KEYS`), described with its
    key; None when all are possible."""
    for key, v in zip(SENSOR_KEYS, (wrench, tactile, pressure), strict=True):
        if v is not None:
            problem = value_problem(key, v)
            if problem:
                return problem
    return None


def _positive(name: str, value) -> float:
    """``value`` as a float; raise naming ``name`` unless it is a finite real number > 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or value <= 0:
        raise ValueError(f"ImpulseMonitor: {name} must be a finite number > 0, got {value!r}")
    return float(value)


def _sample(key: str, value) -> np.ndarray:
    """One sample of ``key`` as float64 of the schema's per-step shape; raise naming the key,
    the shape given and the shape wanted otherwise."""
    want = OBS_FIELDS[key].shape
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SchemaError(f"ImpulseMonitor.update: '{key}' must be a numeric array of shape "
                          f"{want}, got {type(value).__name__}") from e
    if x.shape != want:
        raise SchemaError(f"ImpulseMonitor.update: '{key}' has shape {x.shape}, expected {want} "
                          f"(one sample, {OBS_FIELDS[key].unit})")
    return x


class ImpulseMonitor:
    """Sliding-window impulse monitor over measured signals.

    Args:
        fs: sample rate of ``update`` calls, Hz. The window holds round(DT_REACT·fs) samples.
        warning_fraction: fraction of a force threshold that raises ``warning``.
        f_net, f_peak: force thresholds, N; dt_react: the window, s.

    Every argument must be a finite number > 0 (``ValueError`` otherwise: a NaN threshold would
    never trip, since ``x >= NaN`` is false).
    """

    def __init__(self, fs: float = CONTROL_HZ, warning_fraction: float = WARNING_FRACTION,
                 f_net: float = F_NET, f_peak: float = F_PEAK, dt_react: float = DT_REACT):
        self.fs = _positive("fs", fs)
        self.dt_react = _positive("dt_react", dt_react)
        self.window = max(1, int(round(self.dt_react * self.fs)))
        self.warning_fraction = _positive("warning_fraction", warning_fraction)
        self.f_net_threshold = _positive("f_net", f_net)
        self.f_peak_threshold = _positive("f_peak", f_peak)
        self.i_net_limit = self.f_net_threshold * self.dt_react
        self.i_peak_limit = self.f_peak_threshold * self.dt_react
        self.reset()

    def reset(self) -> None:
        """Forget all samples (they count as zero force again)."""
        self._net = deque([0.0] * self.window, maxlen=self.window)
        self._peak = deque([0.0] * self.window, maxlen=self.window)
        self.last: ImpulseStatus | None = None

    def update(self, wrench, tactile, pressure=None) -> ImpulseStatus:
        """Add one measured sample: wrench (6,) N/N·m, tactile (2, 49, 3) N and, when given,
        pressure (1,) kPa (checked for faults only). An impossible reading sets
        ``fault`` and enters the windows as its :func:`possible_part`.

        Raises:
            SchemaError: a sample of another shape (e.g. a force-only wrench (3,), one tactile
                array (49, 3)) or not numeric, naming the key.
        """
        wrench, tactile = _sample("wrench", wrench), _sample("tactile", tactile)
        if pressure is not None:
            pressure = _sample("pressure", pressure)
        fault = sensor_fault(wrench, tactile, pressure)
        if fault is not None:
            wrench, tactile = possible_part("wrench", wrench), possible_part("tactile", tactile)
        fn = float(net_force(wrench))
        fp = float(peak_taxel_force(tactile))
        self._net.append(fn)
        self._peak.append(fp)
        f_net = float(np.mean(self._net))
        f_peak = float(np.mean(self._peak))
        i_net, i_peak = f_net * self.dt_react, f_peak * self.dt_react
        over_net = i_net >= self.i_net_limit - 1e-9
        over_peak = i_peak >= self.i_peak_limit - 1e-9
        limit = "+".join(n for n, o in (("net", over_net), ("peak", over_peak)) if o) or None
        warning = (f_net >= self.warning_fraction * self.f_net_threshold
                   or f_peak >= self.warning_fraction * self.f_peak_threshold)
        self.last = ImpulseStatus(f_net, f_peak, i_net, i_peak, bool(over_net or over_peak),
                                  limit, bool(warning), fn, fp, fault)
        return self.last


FAILED_OUTCOMES: tuple[Outcome, ...] = (Outcome.TIMEOUT, Outcome.EXCESSIVE_FORCE, Outcome.FAULT)
"""Final outcomes that count as failures in success rates."""
TERMINAL_OUTCOMES: tuple[Outcome, ...] = (Outcome.SUCCESS, Outcome.EXCESSIVE_FORCE, Outcome.FAULT)
"""Outcomes that end an episode at once (``terminated``; a timeout is ``truncated``)."""


def classify_outcome(succeeded: bool, exceeded: bool, elapsed_s: float,
                     timeout_s: float | None = None, fault: bool = False) -> Outcome:
    """Outcome of an episode at one step: a sensor fault wins (the forces that would judge the
    step cannot be trusted), then excessive force (the limit is judged before success), then
    success, then timeout; otherwise still running."""
    from forcediff.schema import EPISODE_TIMEOUT_S

    timeout_s = EPISODE_TIMEOUT_S if timeout_s is None else timeout_s
    if fault:
        return Outcome.FAULT
    if exceeded:
        return Outcome.EXCESSIVE_FORCE
    if succeeded:
        return Outcome.SUCCESS
    if elapsed_s >= timeout_s - 1e-9:
        return Outcome.TIMEOUT
    return Outcome.RUNNING


class EpisodeJudge:
    """The impulse-monitor -> classify -> terminate block of every environment (the simulator
    and the robot): one :class:`ImpulseMonitor` fed each observation's measured wrench,
    tactile and pressure, the step's :class:`Outcome` by :func:`classify_outcome`, and the
    ``terminated`` / ``truncated`` flags of the gymnasium API.

    Args:
        fs: the monitor's sample rate (the control rate), Hz.
    """

    def __init__(self, fs: float = CONTROL_HZ):
        self.monitor = ImpulseMonitor(fs=fs)
        self.outcome = Outcome.RUNNING
        """The outcome after the last :meth:`start` or :meth:`judge`."""

    def start(self, obs) -> ImpulseStatus:
        """A new episode's first observation: empty windows, then this sample; an impossible
        reading ends the episode before it starts (``outcome`` FAULT, else RUNNING)."""
        self.monitor.reset()
        status = self.measure(obs)
        self.outcome = Outcome.FAULT if status.fault is not None else Outcome.RUNNING
        return status

    def measure(self, obs) -> ImpulseStatus:
        """Feed one step's observation (``wrench`` (6,), ``tactile`` (2, 49, 3), ``pressure`` (1,))."""
        return self.monitor.update(obs["wrench"], obs["tactile"], obs["pressure"])

    def judge(self, status: ImpulseStatus, succeeded: bool, elapsed_s: float,
              timeout_s: float | None = None) -> tuple[bool, bool]:
        """The step's outcome from its monitor ``status``, the task's success test and the
        episode clock (s); returns ``(terminated, truncated)``."""
        self.outcome = classify_outcome(succeeded, status.exceeded, elapsed_s, timeout_s,
                                        fault=status.fault is not None)
        return self.outcome in TERMINAL_OUTCOMES, self.outcome == Outcome.TIMEOUT
