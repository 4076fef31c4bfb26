"""GPS week seconds, leap seconds, 10-bit week rollover and local PC time, against cases worked by
hand from the calendar (day counts in the comments)."""
from __future__ import annotations

from datetime import date, datetime, timezone

import numpy as np
import pytest

from labkit.core import gpstime as G


def _utc(*args) -> float:
    return datetime(*args, tzinfo=timezone.utc).timestamp()


def test_epoch_is_week_zero():
    u = G.utc_from_gps(0, 0.0)
    assert u.posix_s == G.GPS_EPOCH_POSIX_S == _utc(1980, 1, 6)
    assert u.sod_s == 0.0


def test_thesis_era_offset_is_14_s():
    # 1980-01-01 .. 2006-01-01: 26 * 365 + 7 leap days = 9497 days; less the 5 to Jan 6 = 9492
    # = 7 * 1356: week 1356 starts Sunday 2006-01-01 00:00 GPS. Wednesday 13:30:14 GPS is
    # sow 3 * 86400 + 48614 = 307814, and 13:30:00 UTC with GPS-UTC = 14 s.
    u = G.utc_from_gps(1356, 307814.0)
    assert u.posix_s == _utc(2006, 1, 4, 13, 30)
    assert u.sod_s == 48600.0
    assert G.leap_seconds_at_utc(_utc(2007, 6, 1)) == 14.0
    assert G.leap_seconds_at_utc(_utc(2008, 12, 31, 23, 59, 59)) == 14.0
    assert G.leap_seconds_at_utc(_utc(2009, 1, 1)) == 15.0


@pytest.mark.parametrize("sow, day, sod", [
    # 1980-01-01 .. 2017-01-01: 37 * 365 + 10 = 13515 days, less 5 = 13510 = 7 * 1930: week 1930
    # starts at 2017-01-01 00:00:00 GPS. The inserted second 2016-12-31 23:59:60 UTC was GPS
    # 00:00:17 (offset 17 before it, 18 after).
    (0.0, date(2016, 12, 31), 86383.0),      # 23:59:43, offset 17
    (16.5, date(2016, 12, 31), 86399.5),     # 23:59:59.5
    (17.25, date(2016, 12, 31), 86400.25),   # 23:59:60.25: the leap second itself
    (18.0, date(2017, 1, 1), 0.0),           # 00:00:00, offset 18
    (86400 + 18.0, date(2017, 1, 2), 0.0),
])
def test_leap_second_boundary_2017(sow, day, sod):
    u = G.utc_from_gps(1930, sow)
    assert int(u.day) == (day - date(1970, 1, 1)).days
    assert float(u.sod_s) == pytest.approx(sod, abs=1e-9)


def test_every_step_is_one_second_and_ends_at_18():
    offsets = [n for _, n in G.LEAP_SECONDS]
    assert offsets == list(range(1, 19))
    assert G.LEAP_SECONDS[0][0] == date(1981, 7, 1) and G.LEAP_SECONDS[-1][0] == date(2017, 1, 1)
    assert G.leap_seconds_at_utc(_utc(2024, 5, 1)) == 18.0


def test_gps_from_utc_inverts_outside_leap_seconds():
    rng = np.random.default_rng(3)
    t = rng.uniform(_utc(1981, 1, 1), _utc(2030, 1, 1), 2000)
    week, sow = G.gps_from_utc(t)
    back = G.utc_from_gps(week, sow).posix_s
    assert np.max(np.abs(back - t)) < 1e-5            # float64 at 1e9 s: ~1e-7 s resolution


@pytest.mark.parametrize("week10, reference, full", [
    (1023, date(1999, 8, 1), 1023),            # the last week before the first rollover
    (0, date(1999, 9, 1), 1024),               # 1999-08-22 00:00 GPS: week 1024 reads 0
    (1023, date(1999, 9, 1), 1023),            # a late record from the old week stays old
    (332, date(2006, 6, 1), 1356),             # the thesis era
    (0, date(2019, 5, 1), 2048),               # 2019-04-07 rollover: week 2048 reads 0
    (1023, date(2019, 4, 10), 2047),
    (1356, date(2006, 6, 1), 1356),            # already a full week number
])
def test_week_rollover(week10, reference, full):
    assert int(G.full_week(week10, reference)) == full


def test_hhmmss_round_trip_and_carry():
    assert G.sod_from_hhmmss("133000.00") == 48600.0
    assert G.sod_from_hhmmss("000001") == 1.0
    assert G.hhmmss(48600.0) == "133000.00"
    assert G.hhmmss(59.999) == "000100.00"           # rounding carries into the minute
    assert G.hhmmss(86400.25) == "235960.25"         # a leap second prints as :60
    for bad in ("13300", "2500000", "1360", "ab0000", "136000.5x"):
        with pytest.raises(ValueError):
            G.sod_from_hhmmss(bad)


def test_resolve_day_crosses_midnight():
    near = _utc(2006, 11, 20, 23, 59, 50)
    t = G.resolve_day([86395.0, 5.0], [near, near + 15])
    assert list(t) == [_utc(2006, 11, 20, 23, 59, 55), _utc(2006, 11, 21, 0, 0, 5)]


@pytest.mark.parametrize("local, tz, fold, utc", [
    # Brazil summer time 2007-10-14 .. 2008-02-17: BRST = UTC-2, else BRT = UTC-3.
    (datetime(2008, 1, 15, 12, 0), "America/Sao_Paulo", 0, datetime(2008, 1, 15, 14, 0)),
    (datetime(2008, 7, 15, 12, 0), "America/Sao_Paulo", 0, datetime(2008, 7, 15, 15, 0)),
    # 2008-02-17 00:00 BRST the clocks went back to 2008-02-16 23:00: 23:30 happened twice.
    (datetime(2008, 2, 16, 23, 30), "America/Sao_Paulo", 0, datetime(2008, 2, 17, 1, 30)),
    (datetime(2008, 2, 16, 23, 30), "America/Sao_Paulo", 1, datetime(2008, 2, 17, 2, 30)),
    # Central Europe: 2021-03-28 02:00 CET became 03:00 CEST.
    (datetime(2021, 3, 28, 1, 30), "Europe/Berlin", 0, datetime(2021, 3, 28, 0, 30)),
    (datetime(2021, 3, 28, 3, 30), "Europe/Berlin", 0, datetime(2021, 3, 28, 1, 30)),
    (datetime(2006, 11, 20, 11, 31, 2), "-03:00", 0, datetime(2006, 11, 20, 14, 31, 2)),
    (datetime(2006, 11, 20, 11, 31, 2), "UTC+0530", 0, datetime(2006, 11, 20, 6, 1, 2)),
])
def test_local_pc_clock_to_utc(local, tz, fold, utc):
    assert G.local_to_utc(local, tz, fold=fold) == utc.replace(tzinfo=timezone.utc)


def test_local_posix_array_uses_the_zone_rules_per_element():
    # Stamps written as local wall time on either side of the 2008-02-17 change in Sao Paulo.
    local = [datetime(2008, 2, 16, 12, tzinfo=timezone.utc).timestamp(),
             datetime(2008, 2, 18, 12, tzinfo=timezone.utc).timestamp()]
    out = G.local_to_utc_posix(local, "America/Sao_Paulo")
    assert list(out - np.array(local)) == [7200.0, 10800.0]


def test_bad_zone_and_time_are_clear_errors():
    with pytest.raises(G.TimeError, match="Mars/Olympus"):
        G.parse_tz("Mars/Olympus")
    with pytest.raises(G.TimeError, match="ISO 8601"):
        G.parse_utc("20/11/2006")
    assert G.parse_utc("2006-11-20T11:31:02-03:00") == datetime(2006, 11, 20, 14, 31, 2,
                                                              tzinfo=timezone.utc)
    assert G.parse_utc("2006-11-20 11:31:02", tz="-03:00").hour == 14
