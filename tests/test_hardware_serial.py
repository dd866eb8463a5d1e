"""Serial protocol, reader and device emulator (over a real pty pair)."""

from __future__ import annotations

import json
import os
import time
import tty

import numpy as np
import pytest

from forcediff.hardware.calibration import CalibrationError, SensorCalibration
from forcediff.hardware.emulator import CORRUPTIONS, DeviceEmulator
from forcediff.hardware.protocol import (
    HEADER_SIZE,
    MSG_PRESSURE,
    MSG_TACTILE,
    MSG_VALVE,
    FrameParser,
    ParserStats,
    ProtocolError,
    SequenceTracker,
    crc16,
    encode_frame,
    pack_pressure,
    pack_tactile,
    unpack_pressure,
    unpack_tactile,
)
from forcediff.hardware.serial_reader import SensorTimeoutError, SerialReader


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    yield master, name
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def test_crc16_is_ccitt_false_check_value():
    # published check value of CRC-16/CCITT-FALSE
    assert crc16(b"123456789") == 0x29B1


def test_frame_layout_matches_the_documented_bytes():
    f = encode_frame(MSG_PRESSURE, 0x1234, 0x0A0B0C0D, pack_pressure(-7, True))
    assert f[:2] == b"\xa5\x5a" and f[2] == 1 and f[3] == MSG_PRESSURE
    assert f[4:6] == b"\x34\x12" and f[6:10] == b"\x0d\x0c\x0b\x0a" and f[10:12] == b"\x05\x00"
    assert f[12:17] == (-7).to_bytes(4, "little", signed=True) + b"\x01"
    assert int.from_bytes(f[17:19], "little") == crc16(f[2:17])
    assert len(f) == HEADER_SIZE + 5 + 2
    with pytest.raises(ProtocolError, match="0x02 needs a 5-byte payload"):
        encode_frame(MSG_PRESSURE, 0, 0, b"\x00")


def test_payload_roundtrip_and_calibration_to_newton(tmp_path):
    counts = np.arange(147, dtype=np.int16).reshape(49, 3) - 70
    sid, back = unpack_tactile(pack_tactile(1, counts))
    assert sid == 1 and np.array_equal(back, counts)
    assert unpack_pressure(pack_pressure(-1234, False)) == (-1234, False)
    cal = SensorCalibration.default()
    cal.tactile_gain[1, 5, 2] = 2e-3
    cal.tactile_offset[1, 5, 2] = 10
    cal.pressure_gain, cal.pressure_offset = 0.02, 100
    path = tmp_path / "cal.json"
    cal.save(path)
    cal2 = SensorCalibration.load(path)
    f = cal2.tactile_newton(1, back)
    assert f.dtype == np.float32
    assert f[5, 2] == pytest.approx((counts[5, 2] - 10) * 2e-3)
    assert f[0, 0] == pytest.approx(counts[0, 0] * 1e-3)
    assert cal2.pressure_kpa(-250) == pytest.approx(-7.0)


def test_calibration_file_errors_name_the_file_and_key(tmp_path):
    p = tmp_path / "bad.json"
    with pytest.raises(CalibrationError, match="not found"):
        SensorCalibration.load(p)
    d = SensorCalibration.default().to_dict()
    d["tactile"]["gain_n_per_count"] = [[1.0, 2.0]]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"bad.json.*tactile.gain_n_per_count.*shape"):
        SensorCalibration.load(p)
    del d["pressure"]
    d["tactile"]["gain_n_per_count"] = 1e-3
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="missing 'pressure.gain_kpa_per_count'"):
        SensorCalibration.load(p)


def test_parser_resyncs_on_garbage_and_keeps_partial_frames():
    frames = [encode_frame(MSG_PRESSURE, i, i * 10, pack_pressure(i, i % 2 == 0)) for i in range(5)]
    stream = b"\x00\xa5\x11garbage\xa5" + frames[0] + frames[1][:7] + b"\xa5\x5a\x01" + frames[2] \
        + frames[3] + b"\xa5"
    p = FrameParser()
    got = []
    for b in range(len(stream)):  # byte by byte: every partial frame on the way
        got += p.feed(stream[b:b + 1])
    got += p.feed(frames[4])
    assert [f.seq for f in got] == [0, 2, 3, 4]
    assert p.pending == 0
    assert p.stats.frames == 4


def test_truncated_frame_whose_crc_matches_by_chance_is_rejected():
    """A frame missing its last byte, followed by the next frame, whose CRC happens to match
    with the next frame's first start byte (probability 1/256): must not be accepted."""
    nxt = encode_frame(MSG_PRESSURE, 2, 0, pack_pressure(0, False))
    for ts in range(100_000):
        f = encode_frame(MSG_PRESSURE, 1, ts, pack_pressure(5, True))
        if f[-1] == nxt[0]:
            break
    else:  # pragma: no cover
        pytest.fail("no coincidence found")
    p = FrameParser()
    got = p.feed(f[:-1] + nxt)
    assert [(g.seq, g.timestamp_us) for g in got] == [(2, 0)]
    assert p.stats.embedded_headers == 1


def test_sequence_tracker_drops_replays_counts_gaps_and_wraps():
    st = ParserStats()
    t = SequenceTracker(st)
    seqs = [65533, 65534, 65534, 65535, 2, 1, 3]
    assert [t.accept(s) for s in seqs] == [True, True, False, True, True, False, True]
    assert st.out_of_order == 2 and st.missed == 2  # 0 and 1 were never seen in order
    # a restarted device (counter back near 0, far behind) is re-acquired after 8 frames
    res = [t.accept(s) for s in range(40000, 40010)]
    assert res[:7] == [False] * 7 and all(res[7:]) and st.restarts == 1


def test_parser_is_independent_of_chunking():
    rng = np.random.default_rng(3)
    frames = [encode_frame(MSG_TACTILE, i, i, pack_tactile(i % 2, rng.integers(-300, 300, (49, 3))))
              for i in range(300)]
    stream = b"".join(frames)
    p = FrameParser()
    got, i = [], 0
    while i < len(stream):
        k = int(rng.integers(1, 700))
        got += p.feed(stream[i:i + k])
        i += k
    assert [g.seq for g in got] == list(range(300))
    assert p.stats.bytes_discarded == 0


def test_fuzz_1e5_frames_over_pty_every_valid_parsed_no_invalid_accepted(pty_pair):
    master, name = pty_pair
    got = []
    reader = SerialReader(name, on_frame=got.append, timeout_s=5.0).start()
    n_cycles = 34_000  # 3 frames per cycle -> 102,000 frames
    emu = DeviceEmulator(master, rate_hz=None, n_cycles=n_cycles, corruption=0.1, seed=7,
                         frames_per_write=64, noise_n=0.3, synthetic_clock=True).start()
    try:
        emu.join(60)
        deadline = time.monotonic() + 30
        while len(got) < len(emu.sent) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        emu.stop()
        reader.close()
    assert emu.error is None
    n_corrupt = sum(emu.corrupted.values())
    assert 3 * n_cycles >= 100_000 and n_corrupt > 9000
    assert all(emu.corrupted[k] > 1500 for k in CORRUPTIONS)
    sent = [(t, s, p) for t, s, p in emu.sent]
    accepted = [(g.frame.msg_type, g.frame.seq, g.frame.payload) for g in got]
    assert accepted == sent  # exactly the intact frames, in order: none lost, none invented
    st = reader.stats
    assert st.out_of_order == emu.corrupted["replay"]
    assert st.crc_errors > 0 and st.bytes_discarded > 0


def _emulated(master, name, **kw):
    emu = DeviceEmulator(master, rate_hz=kw.pop("rate_hz", 200.0), **kw).start()
    reader = SerialReader(name, timeout_s=kw.pop("timeout_s", 0.3)).start()
    return emu, reader


def test_reader_keeps_latest_calibrated_sample_and_times_out_when_silent(pty_pair):
    master, name = pty_pair
    cal = SensorCalibration.default()
    forces = np.zeros((2, 49, 3))
    forces[0, 10] = (0.25, -0.5, -3.0)
    emu = DeviceEmulator(master, calibration=cal, rate_hz=200.0, forces_fn=lambda t: forces).start()
    reader = SerialReader(name, timeout_s=0.3).start()
    try:
        s = reader.wait_for((MSG_TACTILE, 0), timeout_s=2.0)
        sid, counts = unpack_tactile(s.frame.payload)
        f = cal.tactile_newton(sid, counts)
        np.testing.assert_allclose(f[10], [0.25, -0.5, -3.0], atol=1e-6)
        s1 = reader.latest((MSG_TACTILE, 0))
        time.sleep(0.05)
        s2 = reader.latest((MSG_TACTILE, 0))
        assert s2.frame.seq != s1.frame.seq  # keeps updating to the latest
        emu.paused.set()
        time.sleep(0.45)
        with pytest.raises(SensorTimeoutError, match=r"silent: message type 0x01 id 0"):
            reader.latest((MSG_TACTILE, 0))
    finally:
        emu.stop()
        reader.close()


def test_valve_command_reaches_device_and_pressure_follows(pty_pair):
    master, name = pty_pair
    cal = SensorCalibration.default()
    emu = DeviceEmulator(master, calibration=cal, rate_hz=200.0, sealed_kpa=-40.0,
                         pressure_tau_s=0.02).start()
    reader = SerialReader(name, timeout_s=0.5).start()
    try:
        reader.wait_for((MSG_PRESSURE, 0), timeout_s=2.0)
        reader.send(MSG_VALVE, b"\x01")
        time.sleep(0.25)
        raw, valve = unpack_pressure(reader.latest((MSG_PRESSURE, 0)).frame.payload)
        assert valve and emu.valve_commands == [True]
        assert cal.pressure_kpa(raw) < -35.0
    finally:
        emu.stop()
        reader.close()
