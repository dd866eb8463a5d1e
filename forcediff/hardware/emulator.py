"""Device emulator: the tactile + suction board's side of the serial protocol, on a thread.

Used by the tests (over an ``os.openpty()`` pair) and for dry runs without hardware. The
emulated board streams MSG_TACTILE frames for both arrays and MSG_PRESSURE frames at
``rate_hz``, obeys MSG_VALVE commands (line pressure falls toward ``sealed_kpa`` while the
valve is on and ``sealed`` is set, toward ``leak_kpa`` when unsealed, back to 0 kPa when off),
and can corrupt its own byte stream on purpose. Every intact frame it sends is recorded in
``sent`` (msg_type, seq, payload) so a test knows exactly which frames a receiver must accept.

Corruption kinds (one chosen uniformly per corrupted frame):
  ``flip``      one bit flipped, or a burst of up to 16 bits (always caught by CRC-16)
  ``truncate``  only a prefix of the frame is sent
  ``drop``      one byte of the frame is removed
  ``garbage``   random bytes are inserted before the (intact) frame
  ``replay``    an earlier intact frame is sent again before the (intact) frame
"""

from __future__ import annotations

import os
import select
import threading
import time
from typing import Callable

import numpy as np

from forcediff.hardware.calibration import SensorCalibration
from forcediff.hardware.protocol import (
    MSG_PRESSURE,
    MSG_TACTILE,
    MSG_VALVE,
    FrameParser,
    encode_frame,
    pack_pressure,
    pack_tactile,
)

CORRUPTIONS = ("flip", "truncate", "drop", "garbage", "replay")


class DeviceEmulator:
    """Emulated sensor board writing to file descriptor ``fd`` (e.g. a pty master).

    Args:
        fd: file descriptor to write to and read host commands from.
        calibration: maps the emulated forces / pressure to raw counts.
        rate_hz: frame cycles per second (one cycle = left, right, pressure); ``None`` streams
            as fast as the link takes it.
        n_cycles: stop after this many cycles (``None``: run until :meth:`stop`).
        corruption: probability that a frame is corrupted.
        seed: RNG seed (noise and corruption).
        forces_fn: ``forces_fn(t) -> (2, 49, 3)`` N in sensor frames; default zero + noise.
        noise_n: Gaussian tactile noise per axis, N.
        frames_per_write: frames batched into one ``os.write`` (throughput in fuzz runs).
        synthetic_clock: timestamp frames with 100 µs per frame instead of the wall clock, so a
            seeded run produces the same byte stream every time.
    """

    def __init__(self, fd: int, calibration: SensorCalibration | None = None,
                 rate_hz: float | None = 100.0, n_cycles: int | None = None,
                 corruption: float = 0.0, seed: int = 0,
                 forces_fn: Callable[[float], np.ndarray] | None = None, noise_n: float = 0.0,
                 sealed: bool = True, sealed_kpa: float = -40.0, leak_kpa: float = -2.0,
                 pressure_tau_s: float = 0.05, frames_per_write: int = 1, record: bool = True,
                 synthetic_clock: bool = False):
        self.fd = fd
        self.cal = calibration or SensorCalibration.default()
        self.rate_hz = rate_hz
        self.n_cycles = n_cycles
        self.corruption = float(corruption)
        self.rng = np.random.default_rng(seed)
        self.forces_fn = forces_fn
        self.noise_n = noise_n
        self.sealed = sealed
        self.sealed_kpa = sealed_kpa
        self.leak_kpa = leak_kpa
        self.pressure_tau_s = pressure_tau_s
        self.frames_per_write = max(1, int(frames_per_write))
        self.record = record
        self.synthetic_clock = synthetic_clock
        self._n_frames = 0
        self.valve_on = False
        self.pressure_kpa = 0.0
        self.sent: list[tuple[int, int, bytes]] = []
        self.corrupted: dict[str, int] = {k: 0 for k in CORRUPTIONS}
        self.valve_commands: list[bool] = []
        self.paused = threading.Event()
        self.done = threading.Event()
        self._stop = threading.Event()
        self._seq = 0
        self._t0 = time.monotonic()
        self._cmd_parser = FrameParser()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "DeviceEmulator":
        self._thread = threading.Thread(target=self._run, name="DeviceEmulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def join(self, timeout: float | None = None) -> None:
        self.done.wait(timeout)

    # ---------------------------------------------------------------- stream
    def _frame(self, msg_type: int, payload: bytes) -> bytes:
        self._n_frames += 1
        ts = self._n_frames * 100 if self.synthetic_clock else int((time.monotonic() - self._t0) * 1e6)
        data = encode_frame(msg_type, self._seq, ts, payload)
        self._seq = (self._seq + 1) % 65536
        return data, (msg_type, (self._seq - 1) % 65536, payload)

    def _maybe_corrupt(self, data: bytes, rec, out: list, last_valid: list) -> None:
        rng = self.rng
        if self.corruption <= 0 or rng.random() >= self.corruption:
            out.append(data)
            if self.record:
                self.sent.append(rec)
            last_valid.append(data)
            return
        kind = CORRUPTIONS[rng.integers(len(CORRUPTIONS))]
        self.corrupted[kind] += 1
        b = bytearray(data)
        if kind == "flip":
            start = int(rng.integers(len(b) * 8 - 16))
            width = int(rng.integers(1, 17))
            pattern = int(rng.integers(1, 1 << width)) | 1  # lowest bit set: burst starts at start
            for i in range(width):
                if pattern >> i & 1:
                    bit = start + i
                    b[bit // 8] ^= 1 << (bit % 8)
            out.append(bytes(b))
        elif kind == "truncate":
            out.append(bytes(b[: int(rng.integers(1, len(b)))]))
        elif kind == "drop":
            i = int(rng.integers(len(b)))
            out.append(bytes(b[:i] + b[i + 1:]))
        else:
            if kind == "garbage":
                out.append(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes())
            elif last_valid:
                out.append(last_valid[int(rng.integers(max(0, len(last_valid) - 4), len(last_valid)))])
            out.append(data)
            if self.record:
                self.sent.append(rec)
            last_valid.append(data)
        del last_valid[:-8]

    def _forces(self, t: float) -> np.ndarray:
        if self.forces_fn is None:
            f = np.zeros((2, 49, 3))
        else:
            f = np.asarray(self.forces_fn(t), dtype=np.float64)
        if self.noise_n > 0:
            f = f + self.rng.normal(0.0, self.noise_n, f.shape)
        return f

    def _poll_commands(self) -> None:
        while select.select([self.fd], [], [], 0)[0]:
            try:
                data = os.read(self.fd, 4096)
            except OSError:
                return
            if not data:
                return
            for f in self._cmd_parser.feed(data):
                if f.msg_type == MSG_VALVE:
                    self.valve_on = bool(f.payload[0])
                    self.valve_commands.append(self.valve_on)

    def _step_pressure(self, dt: float) -> None:
        target = (self.sealed_kpa if self.sealed else self.leak_kpa) if self.valve_on else 0.0
        a = 1.0 - np.exp(-dt / self.pressure_tau_s) if self.pressure_tau_s > 0 else 1.0
        self.pressure_kpa += a * (target - self.pressure_kpa)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            n = os.write(self.fd, view)
            view = view[n:]

    def _run(self) -> None:
        try:
            out: list[bytes] = []
            last_valid: list[bytes] = []
            cycle, t_prev = 0, time.monotonic()
            next_t = t_prev
            while not self._stop.is_set() and (self.n_cycles is None or cycle < self.n_cycles):
                self._poll_commands()
                if self.paused.is_set():
                    time.sleep(0.005)
                    t_prev = time.monotonic()
                    continue
                now = time.monotonic()
                self._step_pressure(now - t_prev)
                t_prev = now
                forces = self._forces(now - self._t0)
                for sid in (0, 1):
                    self._maybe_corrupt(*self._frame(MSG_TACTILE, pack_tactile(
                        sid, self.cal.tactile_counts(sid, forces[sid]))), out, last_valid)
                self._maybe_corrupt(*self._frame(MSG_PRESSURE, pack_pressure(
                    self.cal.pressure_counts(self.pressure_kpa), self.valve_on)), out, last_valid)
                cycle += 1
                if len(out) >= self.frames_per_write or self.rate_hz is not None:
                    self._write(b"".join(out))
                    out.clear()
                if self.rate_hz is not None:
                    next_t = max(next_t + 1.0 / self.rate_hz, time.monotonic() - 0.5)
                    time.sleep(max(0.0, next_t - time.monotonic()))
            if out:
                self._write(b"".join(out))
        except BaseException as e:
            if not self._stop.is_set():
                self.error = e
        finally:
            self.done.set()
