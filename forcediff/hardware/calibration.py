"""Calibration from raw sensor counts to SI units, loaded from a JSON file.

File format (``format`` must be ``CALIBRATION_FORMAT``)::

    {
      "format": "forcediff.hardware.calibration/1",
      "tactile": {"gain_n_per_count": G, "offset_counts": O},
      "pressure": {"gain_kpa_per_count": g, "offset_counts": o}
    }

G and O are a scalar, or nested lists of shape (2, 49, 3) (sensor [left, right] x taxel x
axis (x, y, z)) for per-taxel-axis calibration. Force = G * (counts - O) in N, sensor frame;
gauge pressure = g * (counts - o) in kPa.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forcediff.schema import N_TACTILE_SENSORS, N_TAXELS

CALIBRATION_FORMAT = "forcediff.hardware.calibration/1"
_TACTILE_SHAPE = (N_TACTILE_SENSORS, N_TAXELS, 3)


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or has wrong shapes; names the file and key."""


@dataclass
class SensorCalibration:
    """Linear calibration. ``tactile_gain``/``tactile_offset``: (2, 49, 3) float64."""

    tactile_gain: np.ndarray
    tactile_offset: np.ndarray
    pressure_gain: float
    pressure_offset: float

    @classmethod
    def default(cls) -> "SensorCalibration":
        """1 mN per count (±32.8 N full scale), 0.01 kPa per count, zero offsets."""
        return cls(np.full(_TACTILE_SHAPE, 1e-3), np.zeros(_TACTILE_SHAPE), 0.01, 0.0)

    def tactile_newton(self, sensor_id: int, counts) -> np.ndarray:
        """(49, 3) raw counts of one sensor -> (49, 3) float32 forces, N."""
        c = np.asarray(counts, dtype=np.float64)
        return ((c - self.tactile_offset[sensor_id]) * self.tactile_gain[sensor_id]).astype(np.float32)

    def tactile_counts(self, sensor_id: int, forces) -> np.ndarray:
        """Inverse of :meth:`tactile_newton` (rounded, saturated to int16), for emulators. A
        NaN force (a dead taxel) is sent as the full-scale count -32768, as a broken channel
        of the board reads."""
        f = np.asarray(forces, dtype=np.float64)
        c = f / self.tactile_gain[sensor_id] + self.tactile_offset[sensor_id]
        c = np.where(np.isnan(c), -32768.0, c)
        return np.clip(np.round(c), -32768, 32767).astype(np.int16)

    def pressure_kpa(self, counts: int) -> float:
        return float((counts - self.pressure_offset) * self.pressure_gain)

    def pressure_counts(self, kpa: float) -> int:
        """Inverse of :meth:`pressure_kpa` (rounded, saturated to int32; NaN, a broken sensor,
        as the full-scale count -2**31), for emulators."""
        c = kpa / self.pressure_gain + self.pressure_offset
        return int(np.clip(round(c), -2**31, 2**31 - 1)) if np.isfinite(c) else -2**31

    # ---------------------------------------------------------------- file io
    def to_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT,
                "tactile": {"gain_n_per_count": self.tactile_gain.tolist(),
                            "offset_counts": self.tactile_offset.tolist()},
                "pressure": {"gain_kpa_per_count": self.pressure_gain,
                             "offset_counts": self.pressure_offset}}

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path) -> "SensorCalibration":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError as e:
            raise CalibrationError(f"calibration file not found: {path}") from e
        except json.JSONDecodeError as e:
            raise CalibrationError(f"calibration file {path} is not valid JSON: {e}") from e
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"calibration file {path}: 'format' must be {CALIBRATION_FORMAT!r}")

        def get(section, key):
            try:
                return d[section][key]
            except (KeyError, TypeError) as e:
                raise CalibrationError(f"calibration file {path}: missing '{section}.{key}'") from e

        def tactile(key):
            a = np.asarray(get("tactile", key), dtype=np.float64)
            try:
                return np.broadcast_to(a, _TACTILE_SHAPE).copy()
            except ValueError as e:
                raise CalibrationError(f"calibration file {path}: 'tactile.{key}' has shape {a.shape}, "
                                       f"needs a scalar or {_TACTILE_SHAPE}") from e

        gain = tactile("gain_n_per_count")
        if np.any(gain == 0):
            raise CalibrationError(f"calibration file {path}: 'tactile.gain_n_per_count' has zeros")
        pg = float(get("pressure", "gain_kpa_per_count"))
        if pg == 0:
            raise CalibrationError(f"calibration file {path}: 'pressure.gain_kpa_per_count' is zero")
        return cls(gain, tactile("offset_counts"), pg, float(get("pressure", "offset_counts")))
