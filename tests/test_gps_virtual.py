"""The GPS simulator and drivers in virtual time, in this process (labkit.testing.VirtualLab):
the receiver's epochs leave at their own instants (the hub stops there), the host stamps each
line with the clock's time, and nothing depends on how busy the machine is."""
from __future__ import annotations

from datetime import datetime, timezone

import pytest

from labkit.core.errors import LinkLost
from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.nmea_gps import NmeaGps
from labkit.sim.gps import GpsFaults, GpsSimulator
from labkit.testing import VirtualLab

START = datetime(2006, 11, 20, 14, 31, 0, tzinfo=timezone.utc)


def drive(driver, sim_kw=None, drv_kw=None, configure=(0.5, ["POS"]), run_s=10.0):
    """Configure, stream run_s of clock time, stop; returns (sim, gps, chunks, errors, lab)."""
    with VirtualLab() as lab:
        sim = GpsSimulator(lab.world, start_utc=START, hub=lab.hub, **(sim_kw or {}))
        sim.start()
        try:
            gps = driver(sim.path, clock=lab.clock, **(drv_kw or {}))
            gps.open()
            gps.identify()
            if configure:
                gps.configure(*configure)
            chunks, errors = [], []
            t_start = lab.clock.now()
            gps.start_stream(chunks.append, on_error=errors.append)
            lab.clock.sleep(run_s)
            gps.stop_stream()
            gps.close()
            return sim, gps, chunks, errors, lab, t_start
        finally:
            sim.stop()


def test_each_epoch_is_received_at_its_instant_and_matches_the_truth():
    offset = 0.3                 # receiver UTC runs 0.3 s ahead: epochs at world k/2 - 0.3
    sim, gps, chunks, errors, lab, t0 = drive(AshtechZ12, {"messages": (), "clock_offset_s": offset})
    epochs = [e for c in chunks for e in c.epochs]
    assert not errors and lab.hub.stalls == 0
    # Every epoch between the start of the stream and the end of the 10 s, none missing.
    assert len(epochs) == 20
    for k, e in enumerate(epochs):
        t_epoch = 0.5 * (k + 1) - offset           # the first after the configuration at t=0
        # virtual time stops at the epoch: the host's stamp is the instant itself, exactly
        assert e.t_rx_s == pytest.approx(t_epoch, abs=1e-9)
        assert e.fix.utc_sod_s == pytest.approx((14 * 3600 + 31 * 60) + 0.5 * (k + 1), abs=1e-6)
        truth = sim.source.fix_at(sim.world_time(START.timestamp() + 0.5 * (k + 1)))
        assert e.fix.lat_deg == pytest.approx(truth.lat_deg, abs=1e-8)   # 1e-6 arc-minute
    # each chunk is stamped with the clock, not the host's own clock
    assert all(0.0 <= c.t_s <= 10.0 for c in chunks)


def test_the_same_bytes_at_the_same_instants_every_time():
    def record():
        _, _, chunks, _, _, _ = drive(AshtechZ12, {"messages": ("POS",), "seed": 3,
                                                   "faults": GpsFaults(corrupt_line_rate=0.2,
                                                                       garbage_rate=0.2)})
        return [(c.t_s, c.raw) for c in chunks]
    a, b = record(), record()
    assert a == b and len(a) >= 20


def test_a_silent_receiver_is_a_lost_link_at_the_exact_instant():
    sim, gps, chunks, errors, lab, _ = drive(
        AshtechZ12, {"messages": (), "faults": GpsFaults(link_loss_at_s=4.2)},
        {"link_timeout_s": 1.0}, run_s=8.0)
    epochs = [e for c in chunks for e in c.epochs]
    # epochs at 0.5 .. 4.0 arrive, the one at 4.5 never leaves; the link is declared lost one
    # link timeout after the last byte, at 5.0 s of clock time
    assert [e.t_rx_s for e in epochs] == pytest.approx([0.5 * k for k in range(1, 9)])
    assert len(errors) == 1 and isinstance(errors[0], LinkLost) and gps.error is errors[0]
    assert "no data for 1 s" in str(errors[0])
    assert lab.hub.stalls == 0


def test_nmea_receiver_listens_identifies_and_streams_in_virtual_time():
    msgs = ("GGA", "GSA", "RMC", "ZDA")
    sim, gps, chunks, errors, lab, _ = drive(
        NmeaGps, {"messages": msgs, "period_s": 1.0},
        {"messages": msgs, "period_s": 1.0, "listen_s": 3.0}, configure=None, run_s=5.0)
    epochs = [e for c in chunks for e in c.epochs]
    assert not errors and lab.hub.stalls == 0
    full = [e for e in epochs if set(e.fix.sentences) == set(msgs)]
    assert len(full) >= 4
    # identify listened until three kinds were heard: the first epoch after t=0, at t=1
    assert full[0].t_rx_s >= 1.0 and all(e.t_rx_s == int(e.t_rx_s) for e in full)


def test_query_position_waits_in_clock_time():
    with VirtualLab() as lab:
        with GpsSimulator(lab.world, start_utc=START, messages=(), hub=lab.hub) as sim:
            gps = AshtechZ12(sim.path, clock=lab.clock, timeout_s=1.0, rid_query=False)
            gps.open()
            lab.clock.sleep(2.25)
            fix = gps.query_position()
            # the answer is the receiver's latest epoch (2.0 s), and asking took no clock time
            assert fix.utc_sod_s == 14 * 3600 + 31 * 60 + 2.0
            assert lab.clock.now() == 2.25
            gps.close()
