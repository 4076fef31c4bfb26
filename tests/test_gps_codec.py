"""The pure sentence codec: framing every byte, statuses, building and reading back."""
from __future__ import annotations

import math
from datetime import date

import pynmea2
import pytest

from labkit.instruments import nmea_codec as C
from labkit.instruments.gps_fix import EpochAssembler
from labkit.session import layout as L

POS = (b"$PASHR,POS,0,08,133014.50,2312.679385,S,04551.550566,W,+0641.200,,090.0,010.0,"
       b"+005.0,01.8,01.0,01.5,,ZX02*1D\r\n")


def test_statuses_agree_with_the_session_layout():
    assert C.LINE_STATUSES == L.GPS_LINE_STATUSES


def test_framer_keeps_every_byte_across_any_split():
    stream = b"\x00ab" + POS + b"$GPGGA,1" + POS + b"x" * 5 + POS[:30]
    for step in (1, 7, 64, len(stream)):
        fr = C.LineFramer()
        pieces = []
        for i in range(0, len(stream), step):
            pieces += fr.feed(stream[i:i + step])
        pieces += fr.flush()
        assert b"".join(p.raw for p in pieces) == stream
        kinds = [p.kind for p in pieces]
        # garbage pieces may come split when the input is; merge runs to compare
        merged = [k for i, k in enumerate(kinds) if i == 0 or k != kinds[i - 1] or k == "line"]
        assert merged == ["garbage", "line", "partial", "line", "garbage", "partial"]


def test_an_endless_line_is_cut_as_partial():
    fr = C.LineFramer()
    pieces = fr.feed(b"$" + b"A" * (C.MAX_LINE_BYTES + 10))
    assert [p.kind for p in pieces] == ["partial"] and fr.flush() == []


@pytest.mark.parametrize("raw, status", [
    (POS, "good"),
    (POS.replace(b"*1D", b"*1d"), "good"),                 # hex case does not matter
    (POS.replace(b"*1D", b"*2D"), "bad-checksum"),
    (POS.replace(b"*1D", b""), "bad-checksum"),            # a receiver always sends one
    (POS.replace(b"*1D", b"*1"), "bad-checksum"),
    (b"$\xff\xfe*00\r\n", "malformed"),
    (C.sentence("XX"), "malformed"),
])
def test_parse_statuses(raw, status):
    assert C.parse_line(raw).status == status


@pytest.mark.parametrize("lat, lon", [(-23.21132308, -45.8591761), (51.4778, -0.0014),
                                      (0.0, 179.9999999), (-89.99999999, 0.5)])
def test_pos_round_trip_in_every_hemisphere(lat, lon):
    raw = C.build_pos(1.0, has_fix=True, lat_deg=lat, lon_deg=lon, h_m=-12.3,
                      vel_ned_mps=(-1.0, -1.0, 0.3), pdop=2.0, hdop=1.0, vdop=1.7, n_sats=5,
                      solution_type=1, firmware="ZX02")
    assert pynmea2.parse(raw.decode().strip(), check=True)
    (e,) = EpochAssembler(("POS",)).feed(C.parse_line(raw), 0.0)
    # ddmm.mmmmmm: rounding at 0.5e-6 arc-minute = 8.3e-9 deg
    assert e.fix.lat_deg == pytest.approx(lat, abs=8.4e-9)
    assert e.fix.lon_deg == pytest.approx(lon, abs=8.4e-9)
    assert e.fix.h_m == -12.3 and e.fix.solution_type == 1
    course = math.degrees(math.atan2(e.fix.vel_ned_mps[1], e.fix.vel_ned_mps[0])) % 360
    assert course == pytest.approx(225.0, abs=0.05)


def test_minutes_that_round_to_60_carry_into_the_degree():
    text, hemi = C._dm_text(22.99999999999, 2, 6, "N", "S")
    assert (text, hemi) == ("2300.000000", "N")


def test_course_empty_when_standing_still_is_zero_velocity():
    raw = C.sentence("GPVTG,,T,,M,0.00,N,0.00,K,A")
    vals = C.sentence_values(C.parse_line(raw))
    assert vals["vel"][:2] == (0.0, 0.0)


def test_rmc_and_zda_dates():
    rmc = C.build_rmc(3600.0, date(2019, 4, 7), has_fix=True, lat_deg=1.0, lon_deg=2.0,
                      vel_ned_mps=(0, 0, 0))
    zda = C.build_zda(3600.0, date(2019, 4, 7))
    assert C.sentence_values(C.parse_line(rmc))["date"] == date(2019, 4, 7)
    assert C.sentence_values(C.parse_line(zda))["date"] == date(2019, 4, 7)


def test_command_split_and_checksum():
    assert C.split_command(b"$PASHS,NME,PER,0.5\r\n") == ["PASHS", "NME", "PER", "0.5"]
    assert C.split_command(b"$PASHS,NME,PER,0.5*5F") == ["PASHS", "NME", "PER", "0.5"]
    for bad in (b"$PASHS,NME,PER,0.5*00", b"PASHS,NME", b"$pashs lower"):
        with pytest.raises(ValueError):
            C.split_command(bad)
