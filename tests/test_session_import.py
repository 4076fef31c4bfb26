"""import_raw: a foreign IMU400CD byte capture becomes a session the reader and calibration take."""
from __future__ import annotations

import struct
from datetime import datetime, timezone

import numpy as np
import pytest
from pandas.testing import assert_frame_equal

from labkit.core.errors import SessionError
from labkit.session.importer import import_raw
from labkit.calib.data import calib_input
from labkit.session.store import SessionStore

RR, GR, G = 200.0, 4.0, 9.80           # the default unit: +-200 deg/s, +-4 g, 1 g = 9.80 m/s^2


def packet(words) -> bytes:
    """A scaled-mode packet built from the data-sheet layout, independently of the codec."""
    body = struct.pack(">6h2H", *words)
    return b"\xff" + body + bytes([sum(body) % 256])


def capture(n, seed=5):
    rng = np.random.default_rng(seed)
    words = np.column_stack([rng.integers(-3000, 3000, (n, 6)), rng.integers(1300, 1500, n),
                             (np.arange(n) * 75 + 40000) % 65536])       # counter wraps
    packets = [packet(w) for w in words]
    return words, packets


def expected_si(words):
    w = np.asarray(words, float)
    return (w[:, 0:3] * RR * 1.5 / 32768, w[:, 3:6] * GR * 1.5 / 32768 * G,
            (w[:, 6] * 5 / 4096 - 1.375) * 44.44)


def test_import_capture_with_garbage_and_a_bad_packet(tmp_path):
    n = 3000
    words, packets = capture(n)
    bad_at = 1234
    corrupt = bytearray(packets[bad_at])
    corrupt[5] ^= 0x10                                    # checksum no longer matches
    packets[bad_at] = bytes(corrupt)
    garbage = b"\x01\x02\x03\x04\x05"
    data = garbage + b"".join(packets) + packets[0][:9]   # the capture stopped mid-packet
    raw = tmp_path / "capture.bin"
    raw.write_bytes(data)
    start = datetime(2026, 3, 1, 12, 0, 0, tzinfo=timezone.utc)
    path = import_raw(raw, tmp_path / "out", rate_hz=133.0, mode="continuous", imu_serial=12345678,
                      mounting_id="M3", start_utc=start, block_bytes=1000)
    assert path.name == "20260301T120000Z_import_133hz_SN12345678_M3.h5"
    keep = np.delete(np.arange(n), bad_at)
    rate, acc, temp = expected_si(words[keep])
    r = SessionStore.open(path)
    assert r.status == "completed"
    imu = r.imu
    assert len(imu) == n - 1
    np.testing.assert_allclose(imu.rate_dps, rate, rtol=0, atol=1e-12)
    np.testing.assert_allclose(imu.accel_mps2, acc, rtol=0, atol=1e-12)
    np.testing.assert_allclose(imu.temp_c, temp, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(imu.counter, words[keep, 7])
    # sample times from the counter (fitted against the nominal rate): the packet lost at
    # bad_at is a gap of two periods, not a shift of every later sample
    assert imu.time_basis == "counter clock model"
    dt = np.diff(imu.t_s) * 133.0
    np.testing.assert_allclose(np.delete(dt, bad_at - 1), 1.0, atol=1e-3)
    assert dt[bad_at - 1] == pytest.approx(2.0, abs=1e-3)
    assert b"".join(SessionStore.iter_raw(path)) == data   # the capture, byte for byte
    q = r.quality
    assert (q["good_packets"], q["bad_packets"]) == (n - 1, 1)
    assert q["skipped_bytes"] >= len(garbage) + 18
    (seg,) = r.segments
    assert (seg.label, seg.kind) == ("imported", "static")
    m = r.meta
    assert m["stream_mode"] == "continuous" and m["nominal_rate_hz"] == 133.0
    assert m["metadata"]["imported"]["bytes"] == len(data)
    ci = calib_input(r)
    assert [(s.kind, s.t_start_s) for s in ci.segments] == [("static", 0.0)]
    assert ci.meta["site_source"].startswith("default")


def test_import_block_size_does_not_change_the_result(tmp_path):
    words, packets = capture(500, seed=9)
    raw = tmp_path / "c.bin"
    raw.write_bytes(b"".join(packets))
    a = import_raw(raw, tmp_path / "a", rate_hz=20.0, mode="polled", block_bytes=37)
    b = import_raw(raw, tmp_path / "b", rate_hz=20.0, mode="polled")
    ra, rb = SessionStore.open(a), SessionStore.open(b)
    assert_frame_equal(ra.imu.frame(), rb.imu.frame())
    assert ra.quality == rb.quality and len(ra.imu) == 500
    # no packet lost: 75 counter ticks per sample at the nominal 20 Hz -> tick = 1 / (20 * 75) s
    assert ra.clock_model["tick_s"] == pytest.approx(1 / (20.0 * 75), rel=1e-9)


def test_import_of_a_rate_record(tmp_path):
    words, packets = capture(400, seed=2)
    raw = tmp_path / "spin.bin"
    raw.write_bytes(b"".join(packets))
    path = import_raw(raw, tmp_path, rate_hz=20.0, mode="polled", table_position_deg=(6.0, 0.0, 0.0),
                      table_rate_dps=(6.0, 0.0, 0.0), label="yaw6",
                      station_yaml="site: {name: X, latitude_deg: 10.5, longitude_deg: 20, height_m: 5}\n")
    ci = calib_input(SessionStore.open(path))
    (seg,) = ci.segments
    assert (seg.label, seg.kind, seg.yaw_rate_dps, seg.attitude_deg) == ("yaw6", "rate", 6.0, (0.0, 0.0, 6.0))
    assert seg.t_end_s == pytest.approx(399 / 20.0)
    assert ci.site.latitude_deg == 10.5


def test_import_errors_name_the_file(tmp_path):
    with pytest.raises(SessionError, match="no such raw capture"):
        import_raw(tmp_path / "none.bin", tmp_path, rate_hz=133.0, mode="continuous")
    raw = tmp_path / "noise.bin"
    raw.write_bytes(bytes(range(0, 250)) * 4)            # no 0xFF: no packet can start
    with pytest.raises(SessionError, match="mode"):
        import_raw(raw, tmp_path / "out", rate_hz=133.0, mode="streaming")
    with pytest.raises(SessionError, match="rate"):
        import_raw(raw, tmp_path / "out", rate_hz=0, mode="continuous")
    with pytest.raises(SessionError, match="no valid IMU400 packets") as e:
        import_raw(raw, tmp_path / "out", rate_hz=133.0, mode="continuous")
    assert str(raw) in str(e.value)
    assert list((tmp_path / "out").iterdir()) == []       # no empty session left behind
