"""gps/ in a session: writer round trip, live (SWMR) reading, the alignment fit against injected
offsets, and a recorded simulator stream."""
from __future__ import annotations

import math
import time
from datetime import date, datetime, timezone

import numpy as np
import pytest

from labkit.core.clock import SimClock
from labkit.core.errors import SessionError
from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.gps_fix import GpsFix
from labkit.session import layout as L
from labkit.session.gps import read_gps
from labkit.session.gps_align import fit_lower_envelope
from labkit.session.store import SessionStore
from labkit.session.writer import SessionWriter
from labkit.sim.gps import GpsSimulator
from labkit.sim.world import World

START = datetime(2006, 11, 20, 14, 31, 0, tzinfo=timezone.utc)
NAN = float("nan")


def writer(tmp_path, gps=True, **kw) -> SessionWriter:
    return SessionWriter.create(tmp_path, start_utc=START, procedure_name="field", imu_serial=None,
                                mounting_id="car", metadata={"stream_mode": "none",
                                                             "nominal_rate_hz": None},
                                procedure_text="", station_yaml="", background_flush=False,
                                gps=gps, **kw)


def fix(sod, has_fix=True, day=None, lat=-23.2):
    return GpsFix(sod, day, lat if has_fix else NAN, -45.86 if has_fix else NAN,
                  600.0 if has_fix else NAN, (1.0, 2.0, 0.1) if has_fix else (NAN,) * 3,
                  1.8, 1.0, 1.5, 8 if has_fix else 2, 0, has_fix)


def test_round_trip(tmp_path):
    w = writer(tmp_path)
    lines = [b"\x00\x01", b"$PASHR,POS,...*00\r\n", b"$PASHR,POS,good*00\r\n", b"$PASHR,PO"]
    statuses = ["garbage", "bad-checksum", "good", "partial"]
    rows = [w.append_gps_raw(ln, 1.0 + i, st) for i, (ln, st) in enumerate(zip(lines, statuses))]
    sod0 = 14 * 3600 + 31 * 60
    w.append_gps_fix(fix(sod0 + 3.0), t_host_s=3.02, line_index=rows[2])
    w.append_gps_fix(fix(sod0 + 3.5, has_fix=False), t_host_s=3.55)
    w.append_gps_fix(fix(sod0 + 4.0, day=date(2006, 11, 20)), t_host_s=NAN)
    w.set_gps_quality(1, 2, 2, 2, 1)
    w.set_gps_identity({"kind": "ashtech", "firmware": "ZX02"})
    w.set_gps_alignment({"method": "lower-envelope", "offset_s": 0.02, "drift": 0.0,
                         "t_ref_s": 3.0, "uncertainty_s": 0.001, "n_fixes": 2,
                         "latency_median_s": 0.01})
    w.close("completed")
    g = read_gps(w.path)
    assert [g.line(i) for i in range(4)] == lines and g.raw == b"".join(lines)
    assert list(g.line_status) == statuses and list(g.line_t_host_s) == [1.0, 2.0, 3.0, 4.0]
    assert len(g) == 3 and list(g.has_fix) == [True, False, True]
    assert list(g.t_rx_s) == [3.0, 3.5, 4.0]
    assert g.utc_s[0] == START.timestamp() + 3.0
    assert list(g.t_s) == pytest.approx([3.02, 3.52, 4.02])     # t_rx + offset
    assert g.line_index[0] == 2 and g.line_index[1] == -1
    assert math.isnan(g.lat_deg[1]) and g.n_sats[1] == 2 and g.vel_ned_mps.shape == (3, 3)
    assert g.quality == dict(zip(L.GPS_QUALITY_FIELDS, (1, 2, 2, 2, 1)))
    assert g.identity["firmware"] == "ZX02" and g.alignment.offset_s == 0.02
    assert SessionStore.open(w.path).status == "completed"   # the rest reads as before


def test_fix_without_date_across_midnight_takes_the_next_day(tmp_path):
    late = datetime(2006, 11, 20, 23, 59, 59, tzinfo=timezone.utc)
    w = SessionWriter.create(tmp_path, start_utc=late, procedure_name="f", imu_serial=None,
                             mounting_id="car", metadata={"stream_mode": "none",
                                                          "nominal_rate_hz": None},
                             procedure_text="", station_yaml="", background_flush=False, gps=True)
    w.append_gps_fix(fix(0.5), t_host_s=1.6)        # 00:00:00.5 on the next day
    w.close("completed")
    assert read_gps(w.path).t_rx_s[0] == pytest.approx(1.5)


def test_live_file_is_readable_while_written(tmp_path):
    w = writer(tmp_path)
    w.append_gps_raw(b"$GPGGA*00\r\n", 0.1, "bad-checksum")
    w.append_gps_fix(fix(52260.0), 0.1)
    w.flush()
    g = read_gps(w.path)
    assert len(g) == 1 and list(g.line_status) == ["bad-checksum"]
    w.close("completed")


def test_session_without_gps(tmp_path):
    w = writer(tmp_path, gps=False)
    with pytest.raises(SessionError, match="no gps/ group"):
        w.append_gps_fix(fix(1.0), 0.0)
    w.close("completed")
    with pytest.raises(SessionError, match="no GPS record"):
        read_gps(w.path)


def test_bad_status_is_refused(tmp_path):
    w = writer(tmp_path)
    with pytest.raises(ValueError, match="status must be one of"):
        w.append_gps_raw(b"x", 0.0, "weird")
    w.close("completed")


# ------------------------------------------------------------------------ alignment fit

@pytest.mark.parametrize("seed", range(8))
def test_lower_envelope_recovers_offset_and_drift(seed):
    rng = np.random.default_rng(seed)
    n, mu = 400, 0.030                               # 200 s at 2 Hz, 30 ms mean latency
    t_rx = np.arange(n) * 0.5
    offset, drift = -1.25, 40e-6
    t_host = t_rx + offset + drift * t_rx + rng.exponential(mu, n)
    a = fit_lower_envelope(t_rx, t_host)
    truth_at_ref = offset + drift * a.t_ref_s
    err = a.offset_s - truth_at_ref
    # Every point lies above the true line, so the true line is feasible and the envelope sits
    # no lower at the centroid: err >= 0 always (up to the solver's tolerance).
    assert err >= -1e-9
    # 2 mu ln(40) / n = 0.55 ms is the 95 % bound the fit reports; 3x that is beyond 1e-4
    # probability for exponential tails (exp(-3 ln 40) = 1.6e-5 per half).
    assert a.uncertainty_s == pytest.approx(2 * mu * math.log(40) / n, rel=0.25)
    assert err <= 3 * a.uncertainty_s
    # drift: the envelope's ends are each within a few mu/(n/2) of the truth over 200 s
    assert abs(a.drift - drift) < 4 * 2 * mu * math.log(40) / n / 100


def test_short_record_fits_no_drift_and_mean_fit_would_be_late():
    rng = np.random.default_rng(1)
    t_rx = np.arange(40) * 0.5                       # 20 s: below MIN_DRIFT_SPAN_S
    t_host = t_rx + 0.7 + rng.exponential(0.05, 40)
    a = fit_lower_envelope(t_rx, t_host)
    assert a.drift == 0.0 and 0 <= a.offset_s - 0.7 <= 0.05 * math.log(1e4) / 40
    assert np.mean(t_host - t_rx) - 0.7 > 0.02        # what a mean would have said


def test_transmission_time_is_taken_off():
    t_rx = np.arange(100) * 1.0
    t_host = t_rx + 0.2 + 110 * 10 / 9600           # a 110-byte line at 9600 8N1
    a = fit_lower_envelope(t_rx, t_host, transmit_s=110 * 10 / 9600)
    assert a.offset_s == pytest.approx(0.2, abs=1e-9)


def test_no_host_times_gives_no_alignment():
    a = fit_lower_envelope([1.0, 2.0], [NAN, NAN])
    assert a.method == "none" and a.n_fixes == 0


# ------------------------------------------------------------------------ recorded stream

def test_recorded_simulator_stream_aligns_to_the_injected_offset(tmp_path):
    clock_offset = 2.75                              # receiver UTC runs 2.75 s ahead
    world = World(clock=SimClock(speed=20.0))
    w = writer(tmp_path)
    with GpsSimulator(world, start_utc=START, clock_offset_s=clock_offset, messages=("POS",),
                      period_s=0.5) as sim:
        # The run clock is the world clock and the session started at its zero at START.
        with AshtechZ12(sim.path, clock=world.clock, rid_query=False, timeout_s=2.0) as gps:
            def record(chunk):
                first = None
                for ln in chunk.lines:
                    row = w.append_gps_raw(ln.raw, chunk.t_s,
                                           ln.status)
                    first = row if first is None else first
                for e in chunk.epochs:
                    w.append_gps_fix(e.fix, e.t_rx_s,
                                     e.first_line_index)
            gps.start_stream(record)
            end = time.monotonic() + 20
            while gps.stats.fixes < 30 and time.monotonic() < end:
                time.sleep(0.02)
            gps.stop_stream()
            st = gps.stats
            w.set_gps_quality(st.good_lines, st.bad_lines, st.skipped_bytes, st.fixes, st.no_fix)
    a = w.fit_gps_alignment()
    w.close("completed")
    g = read_gps(w.path)
    assert len(g) >= 30 and g.alignment.method == "lower-envelope"
    # host - receiver = -clock_offset + latency, latency >= 0: never below the truth; the
    # envelope rests on the fastest of >= 30 deliveries over a pty, far inside the thesis's
    # 0.5 s synchronisation error (0.25 s here).
    err = a.offset_s - (-clock_offset)
    assert -1e-6 <= err < 0.25
    assert np.all(np.abs(g.t_s - (g.t_rx_s - clock_offset)) < 0.25)
    assert all(g.line(int(i)).startswith(b"$PASHR,POS") for i in g.line_index if i >= 0)
