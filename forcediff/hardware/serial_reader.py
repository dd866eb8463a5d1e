"""Background reader of forcediff's serial protocol (pyserial) that keeps the latest sample.

A thread reads whatever bytes arrive, feeds :class:`~forcediff.hardware.protocol.FrameParser`,
drops out-of-order frames (:class:`~forcediff.hardware.protocol.SequenceTracker`) and stores
the newest frame per key (message type, and sensor id for tactile frames). The 10 Hz loop
calls :meth:`SerialReader.latest`, which raises :class:`SensorTimeoutError` when the device
has been silent for longer than ``timeout_s``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

from forcediff.hardware.protocol import (
    MSG_TACTILE,
    Frame,
    FrameParser,
    ParserStats,
    SequenceTracker,
    encode_frame,
)


class SensorTimeoutError(TimeoutError):
    """No valid frame arrived within the timeout; names the port and the frame key."""


class SensorLinkError(RuntimeError):
    """The serial port failed (could not be opened, or the reader thread died)."""


@dataclass(frozen=True)
class Sample:
    """A frame with the host's monotonic receive time, s."""

    frame: Frame
    t_host: float


def frame_key(frame: Frame) -> tuple[int, int]:
    """(message type, sensor id) for tactile frames, (message type, 0) otherwise."""
    if frame.msg_type == MSG_TACTILE:
        return MSG_TACTILE, frame.payload[0]
    return frame.msg_type, 0


class SerialReader:
    """Reads frames from one serial port on a background thread.

    Args:
        port: device path or pyserial URL (``/dev/ttyACM0``, ``/dev/pts/5``, ``loop://``).
        baudrate: line rate (ignored by USB CDC and ptys).
        timeout_s: :meth:`latest` raises when no valid frame of the key arrived for this long, s.
        on_frame: optional callback ``on_frame(sample)`` called on the reader thread for every
            accepted frame (recording, tests).
        serial_factory: constructor of the port, default ``serial.serial_for_url``.
    """

    def __init__(self, port: str, baudrate: int = 1_000_000, timeout_s: float = 0.5,
                 on_frame: Callable[[Sample], None] | None = None, serial_factory=None,
                 read_size: int = 65536):
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = float(timeout_s)
        self.on_frame = on_frame
        self._factory = serial_factory
        self._read_size = read_size
        self.stats = ParserStats()
        self._parser = FrameParser(self.stats)
        self._seq = SequenceTracker(self.stats)
        self._latest: dict[tuple[int, int], Sample] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._serial = None
        self._tx_seq = 0
        self._t_start = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "SerialReader":
        if self._factory is None:
            import serial

            factory = serial.serial_for_url
        else:
            factory = self._factory
        try:
            self._serial = factory(self.port, baudrate=self.baudrate, timeout=0.02)
        except Exception as e:  # serial.SerialException, OSError, ValueError
            raise SensorLinkError(f"cannot open serial port {self.port!r}: {e}") from e
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"SerialReader({self.port})", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._serial is not None:
            try:
                self._serial.close()
            finally:
                self._serial = None

    def __enter__(self) -> "SerialReader":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        ser = self._serial
        try:
            while not self._stop.is_set():
                data = ser.read(max(1, min(ser.in_waiting, self._read_size)))
                if not data:
                    continue
                frames = self._parser.feed(data)
                if not frames:
                    continue
                now = time.monotonic()
                for f in frames:
                    if not self._seq.accept(f.seq):
                        continue
                    s = Sample(f, now)
                    with self._lock:
                        self._latest[frame_key(f)] = s
                    if self.on_frame is not None:
                        self.on_frame(s)
        except BaseException as e:  # report to the control loop instead of dying silently
            if not self._stop.is_set():
                self._error = e

    # ------------------------------------------------------------------ api
    def _check(self) -> None:
        if self._error is not None:
            raise SensorLinkError(f"serial reader on {self.port!r} failed: {self._error!r}") from self._error
        if self._thread is None:
            raise SensorLinkError(f"serial reader on {self.port!r} is not running (call start())")

    def latest(self, key: tuple[int, int]) -> Sample:
        """Newest accepted frame of ``key`` (see :func:`frame_key`).

        Raises:
            SensorTimeoutError: nothing of that key arrived within ``timeout_s``.
            SensorLinkError: the port failed.
        """
        self._check()
        with self._lock:
            s = self._latest.get(key)
        now = time.monotonic()
        last = s.t_host if s is not None else self._t_start
        if now - last > self.timeout_s:
            what = "no frame yet" if s is None else f"last frame {now - last:.2f} s ago"
            raise SensorTimeoutError(
                f"serial device on {self.port!r} silent: message type 0x{key[0]:02x} id {key[1]}, "
                f"{what} (timeout {self.timeout_s:.2f} s); stats {self.stats.as_dict()}")
        return s

    def wait_for(self, key: tuple[int, int], timeout_s: float | None = None) -> Sample:
        """Block until a frame of ``key`` has arrived (at most ``timeout_s``, default the reader's)."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            self._check()
            with self._lock:
                s = self._latest.get(key)
            if s is not None:
                return s
            if time.monotonic() > deadline:
                raise SensorTimeoutError(f"serial device on {self.port!r}: no frame of type "
                                         f"0x{key[0]:02x} id {key[1]} within {timeout_s} s")
            time.sleep(0.005)

    def send(self, msg_type: int, payload: bytes, timestamp_us: int | None = None) -> None:
        """Write one host -> device frame."""
        self._check()
        ts = int((time.monotonic() - self._t_start) * 1e6) if timestamp_us is None else timestamp_us
        self._serial.write(encode_frame(msg_type, self._tx_seq, ts, payload))
        self._serial.flush()
        self._tx_seq += 1
