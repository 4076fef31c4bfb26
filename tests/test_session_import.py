"""import_raw: a foreign IMU400CD byte capture becomes a session the reader and calibration take."""
from __future__ import annotations

import math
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


# --- how the capture was taken: the operator says, or a sidecar does ------------------------
STATION = """base: builtin
site: {name: LAB2, latitude_deg: -22.5, longitude_deg: -45.0, height_m: 600.0}
imu:
  expected_serial: 4242
  units:
    4242: {rate_range_dps: 100.0, g_range: 2.0}
  pass_limits:
    4242: {accel_bias_mg: 5.0}
mounting: {tilt_sigma_deg: 0.02, heading_sigma_deg: 0.5}
"""


def _capture_file(tmp_path, n=400, seed=3):
    words, packets = capture(n, seed=seed)
    raw = tmp_path / "capture.bin"
    raw.write_bytes(b"".join(packets))
    return raw, words


def test_the_command_line_refuses_an_import_without_its_mode(tmp_path):
    from conftest import run_labkit

    raw, _ = _capture_file(tmp_path)
    r = run_labkit("import", raw, "--rate-hz", "20", "--out", tmp_path / "out")
    assert r.returncode == 2
    assert "--mode continuous or --mode polled" in r.stderr and "capture.bin.yaml" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_a_sidecar_gives_mode_rate_and_station_and_the_station_gives_the_rest(tmp_path):
    from conftest import run_labkit

    raw, words = _capture_file(tmp_path)
    (tmp_path / "lab2.yaml").write_text(STATION)
    (tmp_path / "capture.bin.yaml").write_text("mode: polled\nrate_hz: 20\nstation: lab2.yaml\n")
    r = run_labkit("import", raw, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    s = SessionStore.open(r.stdout.strip().splitlines()[-1])
    assert s.stream_mode == "polled" and s.nominal_rate_hz == 20.0
    assert s.imu_serial == 4242                           # the station's expected serial
    assert s.site.name == "LAB2" and s.site_source == "station"
    # the station's scaling for that serial: +-100 deg/s, +-2 g
    np.testing.assert_allclose(s.imu.rate_dps[:, 0], words[:, 0] * 100.0 * 1.5 / 32768, atol=1e-12)
    np.testing.assert_allclose(s.imu.accel_mps2[:, 0], words[:, 3] * 2.0 * 1.5 / 32768 * G,
                               atol=1e-12)
    src = s.meta["metadata"]["imported"]["sources"]
    assert src["mode"] == "sidecar capture.bin.yaml" and "serial" not in src
    # what the calibration then assumes: the polled noise and the station's mounting
    from labkit.calib.run import config_for_session
    cfg = config_for_session(s)
    assert cfg.arw_dps_rthz == pytest.approx(4.5 / 60 * math.sqrt(133.0 / 20.0))
    assert (cfg.tilt_sigma_deg, cfg.heading_sigma_deg, cfg.mounting_source) == \
        (0.02, 0.5, "station")
    assert s.station.pass_limits(4242).accel_bias_mg == 5.0


def test_a_continuous_import_at_a_rate_the_unit_does_not_stream_at_is_refused(tmp_path):
    """The unit streams continuously at its native 133 Hz only: a 20 Hz capture was polled,
    and taken as continuous its sigmas would be sqrt(20 / 133) = 0.39 of what they are."""
    from conftest import run_labkit

    raw, _ = _capture_file(tmp_path)
    with pytest.raises(SessionError, match="--mode polled --rate-hz 20") as e:
        import_raw(raw, tmp_path / "out", rate_hz=20.0, mode="continuous")
    assert str(raw) in str(e.value) and "0.39x too small" in str(e.value)
    r = run_labkit("import", raw, "--mode", "continuous", "--rate-hz", "20", "--out",
                   tmp_path / "cli")
    assert r.returncode == 2 and "streams continuously only at its native 133 Hz" in r.stderr
    assert import_raw(raw, tmp_path / "ok", rate_hz=132.0, mode="continuous").exists()


def test_sidecar_and_command_line_must_agree(tmp_path):
    from conftest import run_labkit

    raw, _ = _capture_file(tmp_path)
    (tmp_path / "capture.bin.yaml").write_text("rate_hz: 20\nmode: polled\n")
    r = run_labkit("import", raw, "--mode", "continuous", "--out", tmp_path / "out")
    assert r.returncode == 2
    assert "capture.bin.yaml:2: mode: the sidecar says 'polled', the command line" in r.stderr
    (tmp_path / "capture.bin.yaml").write_text("rate_hz: 20\nmode: polled\nmodee: x\n")
    r = run_labkit("import", raw, "--out", tmp_path / "out")
    assert r.returncode == 2 and "capture.bin.yaml:3: modee" in r.stderr
    # agreeing values are fine
    (tmp_path / "capture.bin.yaml").write_text("rate_hz: 20\nmode: polled\n")
    r = run_labkit("import", raw, "--mode", "polled", "--serial", "7", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    assert SessionStore.open(r.stdout.strip().splitlines()[-1]).imu_serial == 7


def test_a_report_of_an_import_without_serial_or_operator_prints_no_none(tmp_path):
    from labkit.report.build import ReportOptions, build_report

    rng = np.random.default_rng(1)
    n = 2000                              # 100 s at 20 Hz, a level unit at rest
    w = np.zeros((n, 6))
    w[:, 5] = -9.79 / (4.0 * 1.5 / 32768 * G)
    w = np.round(w + rng.normal(0, 20, (n, 6))).astype(int)
    words = np.column_stack([w, np.full(n, 1400), (np.arange(n) * 75) % 65536])
    raw = tmp_path / "bench.bin"
    raw.write_bytes(b"".join(packet(x) for x in words))
    path = import_raw(raw, tmp_path / "s", rate_hz=20.0, mode="polled")
    index = build_report([str(path)], tmp_path / "r",
                         options=ReportOptions(progress=False, workers=1, integration=False))
    page = open(index, encoding="utf-8").read()
    assert "None" not in page
    assert "IMU SN unknown" in page
