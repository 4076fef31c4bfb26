"""Driver and simulator end to end over the pty: configure, identify, stream, and compare every
decoded fix with the simulator's truth for its epoch."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np
import pytest

from labkit.core.clock import SimClock
from labkit.core.errors import GpsError
from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.nmea_codec import KNOT_MPS
from labkit.instruments.nmea_gps import NmeaGps
from labkit.sim.gps import GpsFaults, GpsSimulator
from labkit.sim.gps_truth import GpsFixTruth, no_fix
from labkit.sim.world import World

START = datetime(2006, 11, 20, 14, 31, 0, tzinfo=timezone.utc)
R_EARTH_M = 6378137.0


@dataclass(frozen=True)
class DrivingAntenna:
    """Constant velocity on a local tangent plane (small-angle lat/lon), no errors; an outage
    between outage_s[0] and outage_s[1]."""

    vel_ned_mps: tuple = (3.0, -4.0, 0.2)
    outage_s: tuple = (-1.0, -1.0)
    lat0_deg: float = -23.2
    lon0_deg: float = -45.86
    h0_m: float = 600.0

    def fix_at(self, t_s):
        vn, ve, vd = self.vel_ned_mps
        lat = self.lat0_deg + math.degrees(vn * t_s / R_EARTH_M)
        lon = self.lon0_deg + math.degrees(ve * t_s / (R_EARTH_M * math.cos(math.radians(lat))))
        h = self.h0_m - vd * t_s
        f = GpsFixTruth(t_s, True, lat, lon, h, self.vel_ned_mps, 2.1, 1.1, 1.7, 9, 0, lat, lon, h,
                        self.vel_ned_mps)
        return no_fix(t_s, f) if self.outage_s[0] <= t_s < self.outage_s[1] else f


def run(driver_cls, sim_kw, drv_kw, configure=None, n_epochs=16, speed=20.0):
    world = World(clock=SimClock(speed=speed))
    source = sim_kw.pop("source", DrivingAntenna())
    sim = GpsSimulator(world, source, start_utc=START, **sim_kw)
    sim.start()
    try:
        gps = driver_cls(sim.path, clock=world.clock, timeout_s=2.0, **drv_kw)
        with gps:
            ident = gps.identify()
            if configure:
                gps.configure(*configure)
            epochs = []
            gps.start_stream(lambda c: epochs.extend(c.epochs))
            end = time.monotonic() + 20
            while len(epochs) < n_epochs and time.monotonic() < end and gps.error is None:
                time.sleep(0.02)
            gps.stop_stream()
            assert gps.error is None
        return sim, gps, ident, epochs
    finally:
        sim.stop()


def epoch_time(sim, fix) -> float:
    """World time of a fix's epoch from its UTC time of day (same day as START here)."""
    day0 = math.floor(START.timestamp() / 86400) * 86400
    return day0 + fix.utc_sod_s - START.timestamp() - sim.clock_offset_s


@pytest.mark.parametrize("vunit", ["dm/s", "m/s"])
def test_ashtech_pos_stream_matches_truth(vunit):
    sim, gps, ident, epochs = run(
        AshtechZ12, {"messages": (), "vertical_velocity_unit": vunit, "clock_offset_s": 1.5},
        {"vertical_velocity_unit": vunit}, configure=(0.5, ["POS"]))
    assert ident.firmware == "ZX02"
    assert len(epochs) >= 16
    t = np.array([epoch_time(sim, e.fix) for e in epochs])
    assert np.allclose(np.diff(t), 0.5)
    for e, t_e in zip(epochs, t):
        truth, fix = sim.source.fix_at(t_e), e.fix
        # POS: latitude to 1e-6 arc-minute (1.7e-8 deg), height to 1 mm, course and speed to
        # 0.1 deg and 0.1 knot (rounding: half of each), vertical to 0.1 of its unit.
        assert fix.lat_deg == pytest.approx(truth.lat_deg, abs=1e-8)
        assert fix.lon_deg == pytest.approx(truth.lon_deg, abs=1e-8)
        assert fix.h_m == pytest.approx(truth.h_m, abs=6e-4)
        speed = math.hypot(*fix.vel_ned_mps[:2])
        assert speed == pytest.approx(5.0, abs=0.05 * KNOT_MPS + 1e-9)
        course = math.degrees(math.atan2(fix.vel_ned_mps[1], fix.vel_ned_mps[0])) % 360
        assert course == pytest.approx(math.degrees(math.atan2(-4, 3)) % 360, abs=0.05 + 1e-9)
        step = 0.1 if vunit == "dm/s" else 1.0
        assert fix.vel_ned_mps[2] == pytest.approx(0.2, abs=0.05 * step + 1e-9)
        assert (fix.pdop, fix.hdop, fix.vdop, fix.n_sats) == (2.1, 1.1, 1.7, 9)


def test_host_receive_times_never_precede_the_epoch():
    # Causality holds whatever the load: a line cannot arrive before its epoch happened.
    offset = -2.0
    sim, gps, _, epochs = run(AshtechZ12, {"messages": ("POS",), "period_s": 0.5,
                                           "clock_offset_s": offset}, {"rid_query": False})
    for e in epochs:
        t_host = e.t_rx_s
        assert t_host >= epoch_time(sim, e.fix) - 1e-6


def test_outage_is_recorded_as_no_fix_epochs():
    sim, gps, _, epochs = run(AshtechZ12, {"messages": (), "source": DrivingAntenna(
        outage_s=(0.0, 1e9))}, {}, configure=(0.5, ["POS"]), n_epochs=6)
    assert epochs and not any(e.fix.has_fix for e in epochs)
    assert gps.stats.no_fix == len(epochs) and gps.stats.fixes == 0


def test_nmea_receiver_end_to_end():
    msgs = ("GGA", "GSA", "RMC", "VTG", "ZDA")
    sim, gps, ident, epochs = run(NmeaGps, {"messages": msgs, "period_s": 1.0},
                                  {"messages": msgs, "period_s": 1.0, "listen_s": 5.0})
    assert set(ident.details["sentences"]) >= {"GGA", "GSA", "RMC"}
    full = [e for e in epochs if set(e.fix.sentences) == set(msgs)]
    assert len(full) >= len(epochs) - 1          # the first may have been joined mid-epoch
    for e in full:
        fix = e.fix
        truth = sim.source.fix_at(epoch_time(sim, fix))
        assert fix.utc_date.isoformat() == "2006-11-20"
        assert fix.lat_deg == pytest.approx(truth.lat_deg, abs=1e-7)   # 1e-5 arc-minute
        assert fix.h_m == pytest.approx(truth.h_m, abs=6e-4)
        assert math.hypot(*fix.vel_ned_mps[:2]) == pytest.approx(5.0, abs=0.005 * KNOT_MPS + 1e-9)
        assert math.isnan(fix.vel_ned_mps[2])                          # NMEA has no vertical


def test_corrupted_lines_are_counted_not_decoded():
    sim, gps, _, epochs = run(AshtechZ12, {"messages": ("POS",), "period_s": 0.5,
                                           "faults": GpsFaults(corrupt_line_rate=0.3,
                                                               garbage_rate=0.3), "seed": 7},
                              {"rid_query": False}, n_epochs=20)
    assert gps.stats.bad_lines > 0 and gps.stats.skipped_bytes > 0
    for e in epochs:                             # every decoded fix is a true one
        truth = sim.source.fix_at(epoch_time(sim, e.fix))
        assert e.fix.lat_deg == pytest.approx(truth.lat_deg, abs=1e-8)


def test_nak_from_the_simulator_is_a_clear_error():
    world = World(clock=SimClock(speed=20.0))
    with GpsSimulator(world, start_utc=START, messages=()) as sim:
        with AshtechZ12(sim.path, timeout_s=2.0, receiver_port="A") as gps:
            gps.set("PASHS,NME,VTG,A,OFF")           # accepted
            with pytest.raises(GpsError, match=r"rejected '\$PASHS,NME,PER,0.25' \(\$PASHR,NAK\)"):
                gps.set("PASHS,NME,PER,0.25")
