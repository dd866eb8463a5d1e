"""Impulse monitor (``forcediff.safety.ImpulseMonitor``) given impossible thresholds or
samples of the wrong shape: a NaN, infinite, zero, negative or non-numeric ``f_net``,
``f_peak``, ``fs``, ``dt_react`` or ``warning_fraction``; a force-only wrench (3,), one tactile
array (49, 3), a pressure of two values, a string.

*Refused cleanly*: ``ValueError`` naming the threshold (``ImpulseMonitor: f_net must be a
finite number > 0, got nan``) or ``SchemaError`` naming the key, its shape and the shape
wanted. *Data lost*: a monitor that was built and never trips (``x >= NaN`` is false: with
``f_net=nan`` no push ever ended an episode). Raw numpy broadcast or axis errors from inside
the update were unclean.
"""

from __future__ import annotations

import numpy as np

from forcediff.safety import ImpulseMonitor
from forcediff.schema import SchemaError

CLASS_NAME = "impulse monitor inputs"


def _threshold(**kw):
    def run() -> str:
        try:
            m = ImpulseMonitor(**kw)
        except ValueError as e:
            name = next(iter(kw))
            if name not in str(e):
                raise AssertionError(str(e)) from e
            return "fine"
        push = [m.update(np.array([-100.0, 0, 0, 0, 0, 0]), np.zeros((2, 49, 3))).exceeded
                for _ in range(20)]
        return "lost" if not any(push) else "fine"
    return run


def _sample(wrench, tactile, pressure=None, key="wrench"):
    def run() -> str:
        try:
            ImpulseMonitor().update(wrench, tactile, pressure)
        except SchemaError as e:
            if f"'{key}'" not in str(e):
                raise AssertionError(str(e)) from e
            return "fine"
        return "lost"
    return run


def cases():
    nan, inf = float("nan"), float("inf")
    t = np.zeros((2, 49, 3))
    return [
        ("f_net=nan", _threshold(f_net=nan)),
        ("f_peak=inf", _threshold(f_peak=inf)),
        ("f_net=0", _threshold(f_net=0.0)),
        ("f_peak=-6", _threshold(f_peak=-6.0)),
        ("fs=nan", _threshold(fs=nan)),
        ("dt_react=0", _threshold(dt_react=0.0)),
        ("warning_fraction=nan", _threshold(warning_fraction=nan)),
        ("f_net='26'", _threshold(f_net="26")),
        ("wrench of shape (3,)", _sample(np.zeros(3), t)),
        ("tactile of shape (49, 3)", _sample(np.zeros(6), np.zeros((49, 3)), key="tactile")),
        ("tactile of shape (1, 49, 3)", _sample(np.zeros(6), np.zeros((1, 49, 3)), key="tactile")),
        ("pressure of shape (2,)", _sample(np.zeros(6), t, np.zeros(2), key="pressure")),
        ("wrench given as a string", _sample("0 0 0 0 0 0", t)),
    ]
