"""Leap seconds and what a receiver's log lacks: the table comes from IERS through a maintained
package (its expiry said); a log across 2016-12-31T23:59:60 is placed on the session clock as
one without it; `labkit import-gps` says which fields the epochs lack and what the navigator
does without them."""
from __future__ import annotations

from datetime import date, datetime, timezone

import numpy as np
import pytest

from labkit.core import gpstime
from labkit.instruments.nmea_codec import build_gga, build_pos, build_rmc
from labkit.session.gps import read_gps

LEAP_DAY = datetime(2016, 12, 31, tzinfo=timezone.utc).timestamp()


def test_the_table_is_iers_s_with_its_expiry():
    # every step since 1981-07-01 is one second, the last (2017-01-01) to 18 s
    steps = gpstime.LEAP_SECONDS
    assert steps[0] == (date(1981, 7, 1), 1) and steps[-1] == (date(2017, 1, 1), 18)
    assert all(b[1] - a[1] == 1 for a, b in zip(steps, steps[1:]))
    assert gpstime.LEAP_TABLE_EXPIRES is not None and gpstime.LEAP_TABLE_EXPIRES.year >= 2025
    assert "valid until" in gpstime.leap_table_note(date(2020, 1, 1))
    assert "expired" in gpstime.leap_table_note(date(2200, 1, 1))


def test_version_and_station_check_show_the_table(labkit_cli):
    r = labkit_cli("--version")
    assert r.returncode == 0 and "leap seconds: IERS table" in r.stdout
    assert str(gpstime.LEAP_TABLE_EXPIRES) in r.stdout


def test_23_59_60_is_one_second_of_elapsed_time():
    t = gpstime.gps_seconds(np.array([LEAP_DAY] * 4 + [LEAP_DAY + 86400.0]),
                            np.array([86398.5, 86399.0, 86399.5, 86400.5, 0.0]))
    assert np.allclose(np.diff(t), [0.5, 0.5, 1.0, 0.5])
    day, sod = gpstime.utc_parts(t)
    assert sod[3] == pytest.approx(86400.5) and day[3] == LEAP_DAY      # 23:59:60.5 that day
    assert gpstime.hhmmss(sod[3]) == "235960.50"


def test_the_simulated_receiver_prints_23_59_60():
    from labkit.sim.gps import GpsSimulator
    from labkit.sim.gps_truth import StaticAntenna

    sim = GpsSimulator(None, StaticAntenna())
    sim._start_posix = LEAP_DAY + 86398.0
    sim._start_gps = float(gpstime.gps_seconds_at(sim._start_posix))
    fix = StaticAntenna().fix_at(0.0)
    lines = [sim._message("POS", fix, sim.receiver_gps(t)) for t in (1.5, 2.0, 2.5, 3.0)]
    assert [ln.split(b",")[4] for ln in lines] == [b"235959.50", b"235960.00", b"235960.50",
                                                   b"000000.00"]


def _log(sod0, day_start, n=40):
    """A $PASHR,POS log of n epochs at 2 Hz from sod0 on the day starting day_start, labels as
    a receiver prints them (23:59:60 where the day has an inserted second)."""
    gps0 = gpstime.gps_seconds(day_start, sod0)
    out = []
    for k in range(n):
        _, sod = gpstime.utc_parts(gps0 + 0.5 * k)
        out.append(build_pos(float(sod), has_fix=True, lat_deg=-23.2, lon_deg=-45.86, h_m=600.0,
                             vel_ned_mps=(1.0, 0.0, 0.0), pdop=1.8, hdop=1.0, vdop=1.5, n_sats=8,
                             solution_type=0, firmware="ZX02"))
    return b"".join(out)


def _session(tmp_path, start_iso):
    from labkit.session.writer import SessionWriter

    w = SessionWriter.create(tmp_path / "s", start_utc=datetime.fromisoformat(start_iso),
                             procedure_name="import_field", imu_serial=None, mounting_id="x",
                             metadata={"simulated": False, "imu_mode": "none",
                                       "nominal_rate_hz": None},
                             procedure_text="", station_yaml="")
    w.close("completed", "test")
    return w.path


@pytest.mark.parametrize("start, sod0, day", [
    ("2016-12-31T23:59:30+00:00", 86390.0, LEAP_DAY),           # across 23:59:60
    ("2016-06-30T23:59:30+00:00", 86390.0, LEAP_DAY - 184 * 86400.0)])   # no leap that night
def test_a_log_across_a_leap_second_lands_where_one_without_does(tmp_path, start, sod0, day):
    """Receiver times on the session clock are elapsed seconds: through 23:59:60 they step by
    0.5 s as on any other night (POSIX differences would put every later fix 1 s early). The
    navigator reads only these times, so the two logs navigate alike."""
    from labkit.session.gps_import import import_gps

    path = _session(tmp_path, start)
    log = tmp_path / "z12.log"
    log.write_bytes(_log(sod0, day))
    res = import_gps(log, path, day=datetime.fromtimestamp(day + 43200, timezone.utc).date())
    assert res.quality["fixes"] == 40
    g = read_gps(path)
    assert np.allclose(np.diff(g.t_rx_s), 0.5) and g.t_rx_s[0] == pytest.approx(20.0)


def test_import_gps_says_what_the_epochs_lack(tmp_path):
    from labkit.session.gps_import import import_gps

    path = _session(tmp_path, "2006-11-20T14:31:00+00:00")
    lines = []
    for k in range(20):
        sod = 52260.0 + 0.5 * k
        kw = dict(has_fix=True, lat_deg=-23.2, lon_deg=-45.86)
        lines += [build_gga(sod, h_m=600.0, n_sats=8, hdop=1.0, solution_type=0, **kw),
                  build_rmc(sod, date(2006, 11, 20), vel_ned_mps=(1.0, 0.0, 0.0), **kw)]
    log = tmp_path / "nmea.log"
    log.write_bytes(b"".join(lines))
    res = import_gps(log, path)
    text = res.summary()
    assert "20 of 20 epochs with a fix lack VDOP" in text
    assert "20 of 20 epochs with a fix lack PDOP" in text
    assert "20 of 20 epochs with a fix lack vertical velocity" in text
    assert "HDOP" not in " ".join(n for n in res.notes if "lack HDOP" in n)
