"""Safety constants, the sliding-window impulse monitor and outcome classification."""

import numpy as np
import pytest

from forcediff import safety
from forcediff.safety import ImpulseMonitor, Outcome, classify_outcome, net_force, peak_taxel_force
from forcediff.schema import WRENCH_FORCE_RANGE_N, SchemaError


def _wrench(fx=0.0, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0):
    return np.array([fx, fy, fz, tx, ty, tz], dtype=np.float32)


def _tactile(norm=0.0, sensor=0, taxel=0):
    t = np.zeros((2, 49, 3), dtype=np.float32)
    t[sensor, taxel] = [0.0, 0.6 * norm, -0.8 * norm]  # |(0, .6, -.8)| = 1
    return t


def test_paper_constants():
    assert safety.F_NET == 26.0 and safety.F_PEAK == 6.0
    assert safety.DT_REACT == pytest.approx(0.8)
    assert safety.I_NET_LIMIT == pytest.approx(20.8) and safety.I_PEAK_LIMIT == pytest.approx(4.8)
    assert safety.WARNING_FRACTION == 0.8
    assert [o.value for o in Outcome] == ["success", "timeout", "excessive_force", "fault", "running"]


@pytest.mark.parametrize("fs, window", [(10.0, 8), (20.0, 16), (5.0, 4)])
def test_window_is_dt_react_times_fs(fs, window):
    assert ImpulseMonitor(fs=fs).window == window


def test_samples_before_the_first_count_as_zero():
    m = ImpulseMonitor()
    s = m.update(_wrench(fx=16.0), _tactile(4.0))
    assert s.f_net == pytest.approx(2.0) and s.i_net == pytest.approx(1.6)
    assert s.f_peak == pytest.approx(0.5) and s.i_peak == pytest.approx(0.4)
    assert s.f_net_now == pytest.approx(16.0) and s.f_peak_now == pytest.approx(4.0)
    s = ImpulseMonitor(fs=20.0).update(_wrench(fx=16.0), _tactile(4.0))
    assert s.f_net == pytest.approx(1.0)  # 16 N / 16 samples
    assert s.i_net == pytest.approx(0.8)  # impulse over the fixed 0.8 s


def test_torques_do_not_count_and_force_is_the_3d_norm():
    m = ImpulseMonitor()
    s = m.update(_wrench(tx=100.0, ty=-50.0, tz=80.0), _tactile())
    assert s.f_net == 0.0 and s.f_net_now == 0.0
    s = m.update(_wrench(fx=3.0, fy=-4.0, fz=12.0, tz=99.0), _tactile())
    assert s.f_net_now == pytest.approx(13.0)
    np.testing.assert_allclose(net_force(np.stack([_wrench(3, 4), _wrench(tx=9)])), [5.0, 0.0])


def test_peak_is_max_over_taxels_first_then_time_average():
    m = ImpulseMonitor()
    m.update(_wrench(), _tactile(4.0, sensor=0, taxel=3))
    s = m.update(_wrench(), _tactile(4.0, sensor=1, taxel=40))
    # max-then-average: (4 + 4) / 8 = 1.0 ; average-then-max would give 0.5
    assert s.f_peak == pytest.approx(1.0)
    t = np.zeros((2, 49, 3))
    t[0, 0] = [1.0, 2.0, -2.0]   # norm 3
    t[1, 9] = [0.0, 0.0, -2.5]   # norm 2.5
    assert peak_taxel_force(t) == pytest.approx(3.0)
    assert peak_taxel_force(np.stack([t, 2 * t])).tolist() == pytest.approx([3.0, 6.0])


@pytest.mark.parametrize("fs", [10.0, 20.0])
def test_net_limit_fires_after_a_full_window_at_threshold(fs):
    m = ImpulseMonitor(fs=fs)
    n = m.window
    for _ in range(n - 1):
        s = m.update(_wrench(fx=-26.0), _tactile())
        assert not s.exceeded and s.limit is None
    assert s.i_net == pytest.approx(26.0 * (n - 1) / n * 0.8)
    s = m.update(_wrench(fx=-26.0), _tactile())
    assert s.exceeded and s.limit == "net" and s.i_net == pytest.approx(20.8)


@pytest.mark.parametrize("fs", [10.0, 20.0])
def test_peak_limit_fires_at_4_8_newton_seconds(fs):
    m = ImpulseMonitor(fs=fs)
    for _ in range(m.window - 1):
        assert not m.update(_wrench(), _tactile(6.0)).exceeded
    s = m.update(_wrench(), _tactile(6.0))
    assert s.exceeded and s.limit == "peak" and s.i_peak == pytest.approx(4.8)
    s = m.update(_wrench(fx=30.0), _tactile(6.5))
    assert s.limit == "peak"  # net average 30 / window still far below 26 N
    for _ in range(m.window):
        s = m.update(_wrench(fx=30.0), _tactile(6.5))
    assert s.limit == "net+peak"
    m.reset()
    assert m.update(_wrench(), _tactile(6.0)).f_peak == pytest.approx(6.0 / m.window)


def test_warning_at_80_percent_of_a_threshold():
    m = ImpulseMonitor()
    for _ in range(8):
        s = m.update(_wrench(fx=20.0), _tactile())
    assert not s.warning  # 20 < 0.8 x 26 = 20.8
    for _ in range(8):
        s = m.update(_wrench(fx=21.0), _tactile())
    assert s.warning and not s.exceeded  # 21 >= 20.8, impulse 16.8 < 20.8
    m.reset()
    for _ in range(8):
        s = m.update(_wrench(), _tactile(4.9))
    assert s.warning and not s.exceeded  # 4.9 >= 4.8


def test_warning_at_another_fraction_and_rate():
    m = ImpulseMonitor(fs=20.0, warning_fraction=0.5)
    for _ in range(16):
        s = m.update(_wrench(fx=12.0), _tactile(2.9))
    assert not s.warning  # 12 < 13 and 2.9 < 3
    for _ in range(16):
        s = m.update(_wrench(fx=13.5), _tactile())
    assert s.warning
    m = ImpulseMonitor(fs=20.0, warning_fraction=0.5)
    for _ in range(8):  # half a window of 6 N -> average 3 N = 0.5 x 6 N
        s = m.update(_wrench(), _tactile(6.0))
    assert s.warning and s.f_peak == pytest.approx(3.0)


def test_invalid_rate_rejected():
    with pytest.raises(ValueError, match="fs"):
        ImpulseMonitor(fs=0)


def test_classify_outcome_precedence():
    assert classify_outcome(True, True, 5.0) is Outcome.EXCESSIVE_FORCE
    assert classify_outcome(True, False, 130.0) is Outcome.SUCCESS
    assert classify_outcome(False, False, 120.0) is Outcome.TIMEOUT
    assert classify_outcome(False, False, 119.9) is Outcome.RUNNING
    assert classify_outcome(False, False, 10.0, timeout_s=10.0) is Outcome.TIMEOUT
    assert classify_outcome(True, True, 130.0, fault=True) is Outcome.FAULT  # a fault wins


def _samples_until_exceeded(monitor, wrenches) -> int:
    for i, w in enumerate(wrenches, 1):
        if monitor.update(w, _tactile()).exceeded:
            return i
    return -1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e9])
def test_impossible_wrench_is_a_fault_and_never_blinds_the_monitor(bad):
    """The issue's example: one non-finite sample made the window mean NaN for 0.8 s."""
    clean = ImpulseMonitor()
    assert _samples_until_exceeded(clean, [_wrench(fx=100.0)] * 8) == 3  # 300/8 N >= 26 N
    m = ImpulseMonitor()
    s = m.update(_wrench(fx=bad), _tactile())
    assert s.fault is not None and "'wrench'[0]" in s.fault
    assert np.isfinite([s.f_net, s.f_peak, s.i_net, s.i_peak]).all()
    if not np.isfinite(bad):  # counts as no force; the push after it is caught as fast as ever
        assert not s.exceeded and _samples_until_exceeded(m, [_wrench(fx=100.0)] * 8) == 3
    else:  # a finite impossible reading counts as the largest possible one
        assert s.f_net_now == pytest.approx(WRENCH_FORCE_RANGE_N)


@pytest.mark.parametrize("key, wrench, tactile, pressure", [
    ("tactile", _wrench(), np.full((2, 49, 3), np.nan, np.float32), None),
    ("tactile", _wrench(), _tactile(40.0), None),            # beyond the skins' range
    ("wrench", _wrench(tz=np.nan), _tactile(), None),         # a torque counts too
    ("pressure", _wrench(), _tactile(), np.array([-150.0])),  # below vacuum
    ("pressure", _wrench(), _tactile(), np.array([np.nan])),
])
def test_every_sensor_reports_impossible_values_as_faults(key, wrench, tactile, pressure):
    s = ImpulseMonitor().update(wrench, tactile, pressure)
    assert s.fault is not None and s.fault.startswith(f"'{key}'")
    ok = ImpulseMonitor().update(_wrench(fx=150.0, tz=30.0), _tactile(29.0), np.array([-100.0]))
    assert ok.fault is None and ok.f_net_now == pytest.approx(150.0)  # large but possible


def test_episode_judge_is_monitor_then_outcome_then_flags():
    """The one monitor -> classify -> terminate block of both envs."""
    from forcediff.safety import EpisodeJudge

    calm = {"wrench": np.zeros(6), "tactile": np.zeros((2, 49, 3)), "pressure": np.zeros(1)}
    push = {**calm, "wrench": np.array([40.0, 0, 0, 0, 0, 0])}
    j = EpisodeJudge()
    s = j.start(calm)
    assert j.outcome == Outcome.RUNNING and s.f_net_now == 0.0
    assert j.judge(j.measure(calm), succeeded=False, elapsed_s=0.1) == (False, False)
    assert j.judge(j.measure(calm), succeeded=True, elapsed_s=0.2) == (True, False)
    assert j.outcome == Outcome.SUCCESS
    assert j.judge(j.measure(calm), succeeded=False, elapsed_s=120.0) == (False, True)
    assert j.outcome == Outcome.TIMEOUT
    j.start(calm)
    for _ in range(8):           # 40 N for the whole 0.8 s window: I_net 32 N s > 20.8
        s = j.measure(push)
    assert s.f_net_now == 40.0 and j.judge(s, succeeded=True, elapsed_s=1.0) == (True, False)
    assert j.outcome == Outcome.EXCESSIVE_FORCE           # judged before success
    j.start({**calm, "pressure": np.array([np.nan])})
    assert j.outcome == Outcome.FAULT                     # an impossible first reading
    assert j.monitor.last.i_net == 0.0                    # start() emptied the windows


@pytest.mark.parametrize("arg", ["fs", "warning_fraction", "f_net", "f_peak", "dt_react"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), 0.0, -26.0, True, "26", None])
def test_monitor_thresholds_must_be_finite_and_positive(arg, value):
    """Reproduction: ImpulseMonitor(f_net=nan) never tripped (``x >= NaN`` is false)."""
    with pytest.raises(ValueError, match=rf"ImpulseMonitor: {arg} must be a finite number > 0, got"):
        ImpulseMonitor(**{arg: value})


def test_monitor_thresholds_given_are_the_ones_that_trip():
    m = ImpulseMonitor(f_net=np.float32(10.0), f_peak=2, dt_react=0.4)
    assert (m.window, m.i_net_limit, m.i_peak_limit) == (4, pytest.approx(4.0), pytest.approx(0.8))
    hits = [m.update(_wrench(fx=-10.0), _tactile()).exceeded for _ in range(4)]
    assert hits == [False, False, False, True]


@pytest.mark.parametrize("wrench, tactile, pressure, match", [
    (np.zeros(3), _tactile(), None, r"'wrench' has shape \(3,\), expected \(6,\)"),
    (_wrench(), np.zeros((49, 3)), None, r"'tactile' has shape \(49, 3\), expected \(2, 49, 3\)"),
    (_wrench(), np.zeros((2, 49)), None, r"'tactile' has shape \(2, 49\)"),
    (np.zeros((1, 6)), _tactile(), None, r"'wrench' has shape \(1, 6\)"),
    (_wrench(), _tactile(), np.zeros(2), r"'pressure' has shape \(2,\), expected \(1,\)"),
    ("fast", _tactile(), None, r"'wrench' must be a numeric array of shape \(6,\), got str"),
    (None, _tactile(), None, r"'wrench' has shape \(\), expected \(6,\)"),
])
def test_monitor_samples_of_the_wrong_shape_are_one_clear_error(wrench, tactile, pressure, match):
    """Unclean before: a force-only wrench (3,) or one tactile array (49, 3) raised numpy's
    broadcast / axis errors from deep inside."""
    with pytest.raises(SchemaError, match=r"ImpulseMonitor.update: " + match):
        ImpulseMonitor().update(wrench, tactile, pressure)
    m = ImpulseMonitor()  # lists of the right shape still work
    assert m.update([0, 0, -30.0, 0, 0, 0], _tactile().tolist(), [0.0]).f_net_now == pytest.approx(30.0)
