"""A field session as the thesis made one: an IMU capture imported without a table, then the
receiver's download added with `labkit import-gps`, all through the command line."""
from __future__ import annotations

import pathlib
import shutil
import struct
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from conftest import run_labkit
from labkit.instruments.nmea_codec import build_pos, sentence
from labkit.session.gps import read_gps
from labkit.session.store import SessionStore

START = datetime(2006, 11, 20, 14, 31, 0, tzinfo=timezone.utc)
# Sao Paulo kept summer time (UTC-2) from 2006-11-05: the PC's 12:31:00 is 14:31:00 UTC.
LOCAL = timedelta(hours=-2)
SOD0 = 14 * 3600 + 31 * 60


def imu_capture(path, n=2000):
    rng = np.random.default_rng(2)
    out = bytearray()
    for k in range(n):
        body = struct.pack(">6h2H", *rng.integers(-3000, 3000, 6), 1400, (k * 75) % 65536)
        out += b"\xff" + body + bytes([sum(body) % 256])
    path.write_bytes(bytes(out))


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("field")
    raw = tmp / "car.bin"
    imu_capture(raw)
    r = run_labkit("import", raw, "--rate-hz", "133", "--mode", "continuous", "--no-table",
                   "--start-utc",
                   "2006-11-20T12:31:00-02:00", "--out", tmp / "sessions")
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


@pytest.fixture
def field_session(imported, tmp_path):
    """A fresh copy of the imported field session for each test."""
    path = tmp_path / pathlib.Path(imported).name
    shutil.copyfile(imported, path)
    return str(path)


def pos(sod, has_fix=True):
    return build_pos(sod, has_fix=has_fix, lat_deg=-23.2, lon_deg=-45.86, h_m=600.0,
                     vel_ned_mps=(1.0, 0.0, 0.0), pdop=1.8, hdop=1.0, vdop=1.5, n_sats=8,
                     solution_type=0, firmware="ZX02")


def test_field_import_has_no_table_segment(field_session):
    r = SessionStore.open(field_session)
    assert r.meta["start_utc"] == "2006-11-20T14:31:00.000000Z"
    assert len(r.segments) == 0 and len(r.imu) == 2000
    assert r.meta["metadata"]["imported"]["table"] is False


def test_stamped_pos_log_is_reduced_and_aligned(tmp_path, field_session):
    rng = np.random.default_rng(9)
    host_minus_rx, floor_s, mu = 0.8, 0.05, 0.02    # PC clock 0.8 s late; latency floor + tail
    lines, n = [], 80
    for k in range(n):
        sod = SOD0 + 5.0 + 0.5 * k
        host_utc = START + timedelta(seconds=sod - SOD0 + host_minus_rx + floor_s
                                     + rng.exponential(mu))
        stamp = (host_utc + LOCAL).replace(tzinfo=None).isoformat(sep=" ", timespec="milliseconds")
        lines.append(stamp.encode() + b" " + pos(sod, has_fix=k % 10 != 3))
    lines.insert(7, b"2006-11-20 12:31:09.000 " + pos(SOD0 + 8.75).replace(b"*", b"*F"))
    lines.insert(20, b"~~ line noise ~~\r\n")
    log = tmp_path / "z12.log"
    log.write_bytes(b"".join(lines))
    r = run_labkit("import-gps", log, "--into", field_session, "--tz", "America/Sao_Paulo")
    assert r.returncode == 0, r.stderr
    assert "alignment lower-envelope over 80 epochs" in r.stdout
    assert "72 with a fix, 8 without" in r.stdout and "1 bad" in r.stdout
    g = read_gps(field_session)
    assert len(g) == n and g.has_fix.sum() == 72
    assert np.allclose(g.t_rx_s, 5.0 + 0.5 * np.arange(n))     # receiver UTC - session start
    err = g.alignment.offset_s - (host_minus_rx + floor_s)
    # The floor stays in the offset; the tail's minimum over 40 epochs a side is ~mu/40; stamps
    # carry 1 ms, so the envelope may sit up to 0.5 ms low.
    assert -0.0005 <= err <= 3 * g.alignment.uncertainty_s + 0.0005
    assert np.allclose(g.t_s, g.t_rx_s + g.alignment.offset_s, atol=1e-3)
    bad = [i for i, s in enumerate(g.line_status) if s == "bad-checksum"]
    assert len(bad) == 1 and b"*F" in g.line(bad[0])
    assert "imported GPS from z12.log" in SessionStore.open(field_session).events[-1].message


def test_unstamped_log_uses_receiver_utc(tmp_path, field_session):
    log = tmp_path / "download.txt"
    log.write_bytes(b"".join(pos(SOD0 + 10.0 + k) for k in range(10)))
    r = run_labkit("import-gps", log, "--into", field_session)
    assert r.returncode == 0, r.stderr
    assert "alignment receiver-utc" in r.stdout
    g = read_gps(field_session)
    assert list(g.t_s) == list(g.t_rx_s) == [10.0 + k for k in range(10)]
    assert np.all(np.isnan(g.t_host_s))


def test_csv_of_week_seconds_with_a_10_bit_week(tmp_path, field_session):
    # 2006-01-01 began week 1356; 2006-11-19 is 322 days = 46 weeks later: week 1402, sent as
    # 1402 - 1024 = 378. Monday 14:31:05 UTC is sow 86400 + 52265 + 14 (GPS-UTC) = 138679.
    csv = tmp_path / "week.csv"
    csv.write_text("week,sow_s,lat_deg,lon_deg,h_m,vel_n_mps,vel_e_mps,vel_d_mps,pdop,n_sats\n"
                   "378,138679.0,-23.2,-45.86,600.0,1.0,0.0,0.0,1.8,8\n"
                   "378,138679.5,,,,,,,,3\n"
                   "# a comment\n"
                   "378,138680.0,-23.2,-45.86,600.5,1.0,0.0,0.0,1.9,8\n")
    r = run_labkit("import-gps", csv, "--into", field_session)
    assert r.returncode == 0, r.stderr
    assert "UTC        2006-11-20T14:31:05.000Z .. 2006-11-20T14:31:06.000Z" in r.stdout
    g = read_gps(field_session)
    assert list(g.t_rx_s) == [5.0, 5.5, 6.0] and list(g.has_fix) == [True, False, True]
    assert g.n_sats[1] == 3 and g.h_m[2] == 600.5


@pytest.mark.parametrize("text, where", [
    ("week,sow_s,lat_deg,lon_deg\n378,1.0,1,2\n", "week.csv:1: h_m: required column missing"),
    ("week,sow_s,lat_deg,lon_deg,h_m\n378,1.0,1,2,3\n378,x,1,2,3\n",
     "week.csv:3: sow_s: 'x' is not a number"),
    ("week,sow_s,lat_deg,lon_deg,h_m,speed\n", "week.csv:1: speed: unknown column"),
])
def test_bad_csv_is_one_clear_line(tmp_path, field_session, text, where):
    csv = tmp_path / "week.csv"
    csv.write_text(text)
    r = run_labkit("import-gps", csv, "--into", field_session)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert where in r.stderr


def test_local_stamps_need_a_zone(tmp_path, field_session):
    log = tmp_path / "z12.log"
    log.write_bytes(b"2006-11-20 12:31:05.100 " + pos(SOD0 + 5.0))
    r = run_labkit("import-gps", log, "--into", field_session)
    assert r.returncode == 2 and "z12.log:1: host time" in r.stderr and "--tz" in r.stderr


def test_not_a_gps_file_and_a_second_import_are_refused(tmp_path, field_session):
    junk = tmp_path / "notes.txt"
    junk.write_text("hello\nworld\n")
    r = run_labkit("import-gps", junk, "--into", field_session)
    assert r.returncode == 2 and "no GPS epoch" in r.stderr
    log = tmp_path / "download.txt"
    log.write_bytes(pos(SOD0 + 1.0) + sentence("GPGSV,1,1,00"))
    assert run_labkit("import-gps", log, "--into", field_session).returncode == 0
    r = run_labkit("import-gps", log, "--into", field_session)
    assert r.returncode == 2 and "already has a GPS record" in r.stderr
