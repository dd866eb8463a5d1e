"""Tactile arrays and the suction unit (line-pressure sensor + solenoid valve) on the serial
protocol of :mod:`forcediff.hardware.protocol`.

Both read the latest sample kept by a :class:`~forcediff.hardware.serial_reader.SerialReader`
(one board may carry both, sharing one reader) and convert raw counts with a
:class:`~forcediff.hardware.calibration.SensorCalibration`.
"""

from __future__ import annotations

import numpy as np

from forcediff.hardware.calibration import SensorCalibration
from forcediff.hardware.protocol import (
    MSG_PRESSURE,
    MSG_TACTILE,
    MSG_VALVE,
    pack_valve,
    unpack_pressure,
    unpack_tactile,
)
from forcediff.hardware.serial_reader import SerialReader
from forcediff.schema import LEFT, N_TACTILE_SENSORS, N_TAXELS, RIGHT, suction_command


class TactileArrays:
    """The two 7x7 triaxial skins. :meth:`read` -> (2, 49, 3) float32 N, sensor frames."""

    def __init__(self, reader: SerialReader, calibration: SensorCalibration | None = None):
        self.reader = reader
        self.cal = calibration or SensorCalibration.default()

    def read(self) -> np.ndarray:
        out = np.empty((N_TACTILE_SENSORS, N_TAXELS, 3), dtype=np.float32)
        for sid in (LEFT, RIGHT):
            sample = self.reader.latest((MSG_TACTILE, sid))
            got, counts = unpack_tactile(sample.frame.payload)
            out[sid] = self.cal.tactile_newton(got, counts)
        return out

    def wait_ready(self, timeout_s: float = 2.0) -> None:
        for sid in (LEFT, RIGHT):
            self.reader.wait_for((MSG_TACTILE, sid), timeout_s)


class SuctionUnit:
    """Line-pressure sensor (kPa gauge) and, when ``valve_on_serial``, the solenoid valve.

    With ``valve_on_serial=False`` the valve is driven elsewhere (e.g. a robot digital
    output, :meth:`forcediff.hardware.flexiv.FlexivArm.set_valve`) and :meth:`set_valve`
    only records the requested state.
    """

    def __init__(self, reader: SerialReader, calibration: SensorCalibration | None = None,
                 valve_on_serial: bool = True):
        self.reader = reader
        self.cal = calibration or SensorCalibration.default()
        self.valve_on_serial = valve_on_serial
        self.valve_on = False

    def read_kpa(self) -> float:
        raw, _ = unpack_pressure(self.reader.latest((MSG_PRESSURE, 0)).frame.payload)
        return self.cal.pressure_kpa(raw)

    def set_valve(self, on: bool) -> None:
        on = suction_command(on)  # NaN refused: bool(NaN) is True
        if self.valve_on_serial and on != self.valve_on:
            self.reader.send(MSG_VALVE, pack_valve(on))
        self.valve_on = on

    def wait_ready(self, timeout_s: float = 2.0) -> None:
        self.reader.wait_for((MSG_PRESSURE, 0), timeout_s)
