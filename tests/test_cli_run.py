"""`labkit run` as the technician meets it: the unit's serial picks its constants, and the data
quality measured while recording can end a run."""
from __future__ import annotations

import re

import numpy as np
import pytest

from conftest import PROCEDURES, run_labkit, session_of
from labkit.session.store import SessionStore

SIM_SERIAL = 10597059                 # the IMU simulator's serial number


def short_static(tmp_path, check: str = "packet_loss_max: 0.001", record_s: int = 10):
    text = (PROCEDURES / "static_133hz.yaml").read_text()
    text = text.replace("duration_s: 600", f"duration_s: {record_s}").replace(
        "duration_s: 30", "duration_s: 2").replace("packet_loss_max: 0.001", check)
    path = tmp_path / "short.yaml"
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ units by serial

@pytest.fixture(scope="module")
def two_units(tmp_path_factory):
    """One seed, one procedure, two stations: the default constants, and an entry for the
    simulator's serial with the gyro range doubled."""
    tmp = tmp_path_factory.mktemp("units")
    proc = short_static(tmp)
    station = tmp / "lab.yaml"
    station.write_text(f"base: builtin\nimu:\n  units:\n    {SIM_SERIAL}: {{rate_range_dps: 400.0}}\n")
    runs = {}
    for name, extra in (("default", []), ("entry", ["--station", station])):
        runs[name] = run_labkit("run", proc, *extra, "--seed", "21", "--no-calibrate",
                                "--out", tmp / name, cwd=tmp)
    return runs


def test_the_serial_s_entry_scales_the_gyro(two_units):
    a, b = (SessionStore.open(session_of(two_units[k])) for k in ("default", "entry"))
    # Virtual time and one seed: the unit sent the very same bytes to both runs ...
    assert b"".join(SessionStore.iter_raw(a.path)) == b"".join(SessionStore.iter_raw(b.path))
    # ... and only the constants differ: +-400 deg/s full scale instead of +-200 doubles every
    # gyro value exactly (the factor 2 is exact in binary floating point); accelerometers agree.
    assert len(a.imu) == len(b.imu) > 1000
    assert np.array_equal(b.imu.rate_dps, 2.0 * a.imu.rate_dps)
    assert np.array_equal(b.imu.accel_mps2, a.imu.accel_mps2)
    # The earth rate and the bias are not zero: the comparison is not one of zeros.
    assert np.abs(a.imu.rate_dps.mean(axis=0)).max() > 0.05


def test_which_constants_were_used_is_said_and_recorded(two_units):
    default, entry = two_units["default"], two_units["entry"]
    assert (f"IMU SN {SIM_SERIAL}: no units entry for this serial in the station; using "
            "'default' scaled-mode constants") in default.stderr
    assert (f"IMU SN {SIM_SERIAL}: scaled-mode constants from the station's entry for this "
            "unit") in entry.stderr
    meta = SessionStore.open(session_of(entry)).meta["metadata"]
    assert "station's entry" in meta["imu_units"]


def test_a_wrong_expected_serial_refuses_before_the_table(tmp_path):
    station = tmp_path / "lab.yaml"
    station.write_text("base: builtin\nimu:\n  expected_serial: 4242\n")
    out = tmp_path / "out"
    r = run_labkit("run", short_static(tmp_path), "--station", station, "--out", out, cwd=tmp_path,
                   timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = r.stderr.strip().splitlines()[-1]
    assert err.startswith("labkit run: error: ") and f"IMU serial {SIM_SERIAL}" in err
    assert "expected serial 4242" in err and "nothing was sent to the table" in err
    assert not list(out.glob("*.h5"))
    for log in (out / ".labkit").glob("sim-table-*.log"):
        heard = [ln.partition("\t")[2] for ln in log.read_text().splitlines()]
        assert [ln for ln in heard if "?" not in ln] == []   # asked how it is, never told


# ------------------------------------------------------------------------------ timing faults

QUALITY = re.compile(r"timing: (\d+) backward, (\d+) gaps, (\d+) duplicates")


@pytest.mark.parametrize("limit, status, code", [(0, "aborted", 1), (100_000, "completed", 0)])
def test_timing_faults_max_can_fail_a_run(tmp_path, limit, status, code):
    # One byte in 500 dropped on the IMU link loses packets: gaps in the unit's counter.
    r = run_labkit("run", short_static(tmp_path, f"timing_faults_max: {limit}", record_s=20),
                   "--seed", "9", "--no-calibrate", "--sim-fault", "drop_byte_rate=0.002",
                   "--out", tmp_path, cwd=tmp_path)
    assert r.returncode == code, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 4 and lines[0].startswith(f"status: {status} (")
    assert lines[1] == "table safe: all axes off, interlocks open (read back)"
    assert lines[2].startswith("data quality: ") and lines[3].endswith(".h5")
    if status == "aborted":
        assert "check failed (line 22): timing faults" in lines[0] and "(limit 0)" in lines[0]
    backward, gaps, dups = map(int, QUALITY.search(lines[2]).groups())
    assert gaps > 0
    s = SessionStore.open(session_of(r))
    assert (s.timing["backward"], s.timing["gaps"], s.timing["duplicates"]) == (backward, gaps, dups)
    info = run_labkit("info", s.path, timeout=60)
    assert f"timing     {backward} backward, {gaps} gaps, {dups} duplicates" in info.stdout
