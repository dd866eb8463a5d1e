"""forcediff's framed binary serial protocol for the tactile arrays and the suction unit.

One serial link carries frames in both directions (device -> host: sensor samples;
host -> device: commands). All integers are little-endian.

Frame layout (``HEADER_SIZE`` = 12 bytes, then the payload, then 2 CRC bytes)::

    offset size field
    0      2    start bytes 0xA5 0x5A
    2      1    protocol version (PROTOCOL_VERSION = 1)
    3      1    message type (see MSG_*)
    4      2    sequence number, u16, +1 per frame sent by that end, wraps 65535 -> 0
    6      4    device timestamp, u32 microseconds, free-running, wraps after ~71.6 min
    10     2    payload length n, u16 (must equal PAYLOAD_SIZES[type])
    12     n    payload
    12+n   2    CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)
                over bytes 2 .. 12+n-1 (version through payload; start bytes excluded)

Message types and payloads:

``MSG_TACTILE`` (0x01, device -> host), 295 bytes
    u8 sensor id (0 = left, 1 = right), then 49 x 3 int16 raw counts, taxel-major,
    axes (x shear, y shear, z normal) in the sensor frame of forcediff.schema.
``MSG_PRESSURE`` (0x02, device -> host), 5 bytes
    int32 raw line-pressure counts, u8 valve state as driven by the device (0/1).
``MSG_VALVE`` (0x81, host -> device), 1 byte
    u8 requested valve state (0 = vent / off, 1 = vacuum on).

Raw counts become SI units through :mod:`forcediff.hardware.calibration`.

A frame is accepted only if its start bytes, version, type, length and CRC are all valid;
otherwise the parser discards one byte and searches for the next start sequence
(resynchronisation). A CRC-valid frame is still rejected when a complete valid header
(start bytes, version, type, matching length) begins anywhere inside it: that is the
signature of a truncated frame merged with its successor whose CRC matched by chance (1 in
256 when exactly one byte was lost). Sequence numbers are judged by :class:`SequenceTracker`. CRC-16
detects every error burst of up to 16 bits and every odd number of bit errors; for other
random corruption of a frame whose header survives, the undetected rate is 2^-16.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

SOF: bytes = b"\xa5\x5a"
PROTOCOL_VERSION: int = 1
HEADER_SIZE: int = 12
CRC_SIZE: int = 2
_HEADER = struct.Struct("<BBHIH")  # version, type, seq, timestamp_us, length (after SOF)
_CRC = struct.Struct("<H")

MSG_TACTILE: int = 0x01
MSG_PRESSURE: int = 0x02
MSG_VALVE: int = 0x81

TACTILE_COUNTS: int = 49 * 3
PAYLOAD_SIZES: dict[int, int] = {MSG_TACTILE: 1 + 2 * TACTILE_COUNTS, MSG_PRESSURE: 5, MSG_VALVE: 1}
"""Exact payload length of each message type, bytes."""
MAX_FRAME_SIZE: int = HEADER_SIZE + max(PAYLOAD_SIZES.values()) + CRC_SIZE
SEQ_MOD: int = 1 << 16
TIMESTAMP_MOD: int = 1 << 32


class ProtocolError(ValueError):
    """A frame cannot be built (bad type or payload length)."""


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Frame:
    """One accepted frame. ``timestamp_us``: device clock, µs (u32, wraps)."""

    msg_type: int
    seq: int
    timestamp_us: int
    payload: bytes


def encode_frame(msg_type: int, seq: int, timestamp_us: int, payload: bytes) -> bytes:
    """Serialise one frame (see the module docstring for the layout)."""
    expected = PAYLOAD_SIZES.get(msg_type)
    if expected is None:
        raise ProtocolError(f"unknown message type 0x{msg_type:02x}")
    if len(payload) != expected:
        raise ProtocolError(f"message type 0x{msg_type:02x} needs a {expected}-byte payload, "
                            f"got {len(payload)}")
    body = _HEADER.pack(PROTOCOL_VERSION, msg_type, seq % SEQ_MOD, timestamp_us % TIMESTAMP_MOD,
                        len(payload)) + bytes(payload)
    return SOF + body + _CRC.pack(crc16(body))


@dataclass
class ParserStats:
    """Counters of everything the parser rejected or skipped."""

    frames: int = 0
    """Frames with a valid header and CRC."""
    crc_errors: int = 0
    bad_headers: int = 0
    """Start bytes followed by an unknown version, type or a wrong length."""
    bytes_discarded: int = 0
    """Bytes skipped while resynchronising."""
    out_of_order: int = 0
    """Valid frames dropped because their sequence number was not newer (replays, reordering)."""
    embedded_headers: int = 0
    """CRC-valid frames rejected because a valid header starts inside them (a truncated
    frame merged with its successor)."""
    missed: int = 0
    """Frames inferred lost from gaps in the sequence numbers."""
    restarts: int = 0
    """Times the sequence tracking was reset (device restart)."""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class FrameParser:
    """Incremental, resynchronising frame parser.

    ``feed(data)`` takes any chunk of the byte stream (partial frames are kept until the rest
    arrives) and returns the frames completed by it that pass every check. It never raises on
    stream content.
    """

    def __init__(self, stats: ParserStats | None = None):
        self._buf = bytearray()
        self.stats = stats if stats is not None else ParserStats()

    def feed(self, data) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        pos, n = 0, len(buf)
        stats = self.stats
        unpack_header, sizes, crc, unpack_crc = _HEADER.unpack_from, PAYLOAD_SIZES, crc16, _CRC.unpack_from
        view = memoryview(buf)
        try:
            while True:
                idx = buf.find(SOF, pos)
                if idx < 0:
                    # keep a trailing first start byte; everything else is garbage
                    keep = n - 1 if n > pos and buf[n - 1] == SOF[0] else n
                    stats.bytes_discarded += keep - pos
                    pos = keep
                    break
                if idx > pos:
                    stats.bytes_discarded += idx - pos
                    pos = idx
                if n - idx < HEADER_SIZE:
                    break
                version, msg_type, seq, ts, length = unpack_header(buf, idx + 2)
                if version != PROTOCOL_VERSION or sizes.get(msg_type) != length:
                    stats.bad_headers += 1
                    stats.bytes_discarded += 1
                    pos = idx + 1
                    continue
                end = idx + HEADER_SIZE + length
                if n < end + CRC_SIZE:
                    break
                if crc(view[idx + 2:end]) != unpack_crc(buf, end)[0]:
                    stats.crc_errors += 1
                    stats.bytes_discarded += 1
                    pos = idx + 1
                    continue
                verdict = self._embedded_header(buf, idx, end + CRC_SIZE, n)
                if verdict is None:  # a start sequence straddles the frame's end: need more bytes
                    break
                if verdict:
                    stats.embedded_headers += 1
                    stats.bytes_discarded += 1
                    pos = idx + 1
                    continue
                stats.frames += 1
                out.append(Frame(msg_type, seq, ts, bytes(view[idx + HEADER_SIZE:end])))
                pos = end + CRC_SIZE
        finally:
            view.release()
        del buf[:pos]
        return out

    @staticmethod
    def _embedded_header(buf: bytearray, idx: int, frame_end: int, n: int):
        """Whether a valid header starts inside the CRC-valid frame at ``buf[idx:frame_end]``.

        Returns True (reject: the frame is probably a truncated one merged with the next
        frame, whose CRC happens to match), False (accept) or None (undecided until more
        bytes arrive).
        """
        p = idx + 1
        while True:
            p = buf.find(SOF[0], p, frame_end)
            if p < 0:
                return False
            avail = min(n, p + HEADER_SIZE) - p
            cand = bytes(buf[p:p + avail])
            if avail < HEADER_SIZE:
                # decide on what is there; wait only while everything so far is consistent
                ok = cand[:2] == SOF[:avail]
                if ok and avail > 2:
                    ok = cand[2] == PROTOCOL_VERSION
                if ok and avail > 3:
                    ok = cand[3] in PAYLOAD_SIZES
                if ok:
                    return None
            elif cand[:2] == SOF:
                version, msg_type, _, _, length = _HEADER.unpack_from(cand, 2)
                if version == PROTOCOL_VERSION and PAYLOAD_SIZES.get(msg_type) == length:
                    return True
            p += 1

    @property
    def pending(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)


@dataclass
class SequenceTracker:
    """Accepts frames whose u16 sequence number is newer than the last accepted one.

    "Newer" means (seq - last) mod 65536 in [1, 32767]. Gaps count as missed frames; a frame
    that is not newer (a replay or a reordered frame) is rejected. After ``restart_after``
    consecutive rejections the device is taken to have restarted its counter and tracking
    restarts from the current frame.
    """

    stats: ParserStats
    restart_after: int = 8
    last: int | None = None
    _rejected_run: int = field(default=0, repr=False)

    def accept(self, seq: int) -> bool:
        if self.last is None:
            self.last = seq
            return True
        d = (seq - self.last) % SEQ_MOD
        if 0 < d < SEQ_MOD // 2:
            self.stats.missed += d - 1
            self.last = seq
            self._rejected_run = 0
            return True
        self._rejected_run += 1
        if self._rejected_run >= self.restart_after:
            self.stats.restarts += 1
            self.last = seq
            self._rejected_run = 0
            return True
        self.stats.out_of_order += 1
        return False

    def reset(self) -> None:
        self.last = None
        self._rejected_run = 0


# --------------------------------------------------------------------------------------
# Payloads
# --------------------------------------------------------------------------------------
_PRESSURE = struct.Struct("<iB")


def pack_tactile(sensor_id: int, counts) -> bytes:
    """MSG_TACTILE payload from a sensor id (0/1) and (49, 3) int16 raw counts."""
    import numpy as np

    c = np.asarray(counts)
    if c.shape != (49, 3):
        raise ProtocolError(f"tactile counts must have shape (49, 3), got {c.shape}")
    if sensor_id not in (0, 1):
        raise ProtocolError(f"tactile sensor id must be 0 (left) or 1 (right), got {sensor_id}")
    return bytes([sensor_id]) + np.ascontiguousarray(c, dtype="<i2").tobytes()


def unpack_tactile(payload: bytes):
    """MSG_TACTILE payload -> (sensor id, (49, 3) int16 raw counts)."""
    import numpy as np

    return payload[0], np.frombuffer(payload, dtype="<i2", offset=1).reshape(49, 3)


def pack_pressure(raw_counts: int, valve_on: bool) -> bytes:
    """MSG_PRESSURE payload: int32 raw line-pressure counts and the valve state."""
    return _PRESSURE.pack(int(raw_counts), 1 if valve_on else 0)


def unpack_pressure(payload: bytes) -> tuple[int, bool]:
    """MSG_PRESSURE payload -> (raw counts, valve on)."""
    raw, valve = _PRESSURE.unpack(payload)
    return raw, bool(valve)


def pack_valve(on: bool) -> bytes:
    """MSG_VALVE payload."""
    return bytes([1 if on else 0])
