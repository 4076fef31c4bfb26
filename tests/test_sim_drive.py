"""One world for a drive: the vehicle world of a scenario moves the IMU simulator and feeds the
GPS simulator, in virtual time; the truth kept for the session rebuilds the same drive."""
from __future__ import annotations

import math

import numpy as np
import pytest

from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.imu400 import Imu400
from labkit.sim.drive import drive_truth
from labkit.sim.imu_errors import constant_offsets
from labkit.sim.serve import SimConfig, start_in_process

RECORD_S = 30.0                 # inside the short scenario's 60 s parked at the start


@pytest.fixture(scope="module")
def drive():
    with start_in_process(SimConfig(scenario="short", seed=5)) as h:
        clock = h.make_clock()
        imu = Imu400(h.imu_port, clock=clock, link_timeout_s=0.25)
        gps = AshtechZ12(h.gps_port, clock=clock, rid_query=False)
        imu.open()
        gps.open()
        gps.configure(0.5, ["POS"])
        imu.set_scaled()
        samples, epochs = [], []
        imu.start_stream(lambda c: samples.append(c.samples), mode="polled", rate_hz=20)
        gps.start_stream(lambda c: epochs.extend(c.epochs))
        clock.sleep(RECORD_S)
        imu.stop_stream()
        gps.close()
        imu.close()
        clock.close()
        yield h, samples, epochs


def test_there_is_no_table_in_a_car(drive):
    h, _, _ = drive
    assert h.table_resource is None and h.table_sim is None
    assert h.truth["drive"]["scenario"] == "short" and h.hub.stalls == 0


def test_gps_reports_the_scenarios_receiver_and_the_stored_truth_rebuilds_it(drive):
    h, _, epochs = drive
    sim = h.gps_sim
    rebuilt = drive_truth(h.truth["drive"])
    assert len(epochs) == int(RECORD_S / 0.5)
    for e in epochs:
        t = e.t_rx_s                              # virtual time: the epoch's own instant
        truth = sim.source.fix_at(t)
        again = rebuilt.gps.fix_at(t)
        # POS carries latitude to 1e-6 arc-minute (1.7e-8 deg) and height to 1 mm
        assert e.fix.lat_deg == pytest.approx(truth.lat_deg, abs=2e-8)
        assert e.fix.lon_deg == pytest.approx(truth.lon_deg, abs=2e-8)
        assert e.fix.h_m == pytest.approx(truth.h_m, abs=6e-4)
        assert (again.lat_deg, again.lon_deg, again.h_m) == (truth.lat_deg, truth.lon_deg,
                                                             truth.h_m)
        # the antenna, not the IMU: the truth is the mast top through the lever arm
        ant = rebuilt.world.antenna(np.array([t]))
        assert truth.true_h_m == pytest.approx(float(ant.h_m[0]), abs=1e-9)


def test_the_parked_car_is_what_the_imu_feels(drive):
    """The mean over the record equals the vehicle world's specific force and rate (gravity
    through the mount's -0.49 deg pitch, Earth rate) plus the unit's constant offsets.

    Tolerance, 4 sigma of the mean: each polled sample carries the native 133 Hz white noise,
    sigma = RW sqrt(133): accel 1/60 sqrt(133) = 0.192 m/s^2, gyro 4.5/60 sqrt(133) = 0.865 deg/s,
    over N = 600 samples 0.0078 m/s^2 and 0.035 deg/s; plus the in-run bias wander (Gauss-Markov,
    sigma 5e-4 m/s^2 and 0.01 deg/s, 100 s: not averaged out in 30 s) and half the output
    resolution (0.6 mg / 2 = 0.003 m/s^2, 0.025 deg/s) -> 0.034 m/s^2 and 0.16 deg/s."""
    h, samples, _ = drive
    imu = h.imu_sim
    accel = np.concatenate([s.accel_mps2 for s in samples])
    rate = np.concatenate([s.rate_dps for s in samples])
    assert abs(len(accel) - 20 * RECORD_S) <= 2
    w_rps, f_mps2 = h.imu_sim.world.imu_inputs(np.array([10.0]))
    u = imu.unit
    d_gyro, d_accel = constant_offsets(imu.errors, imu.truth.turn_on, np.rad2deg(w_rps[0]),
                                       f_mps2[0], u.rate_range_dps, u.g_range, u.g_mps2)
    tol_a = 4 * math.hypot(0.192 / math.sqrt(600), 5e-4) + 0.003
    tol_g = 4 * math.hypot(0.865 / math.sqrt(600), 0.01) + 0.025
    assert accel.mean(0) == pytest.approx(f_mps2[0] + d_accel, abs=tol_a)
    assert rate.mean(0) == pytest.approx(np.rad2deg(w_rps[0]) + d_gyro, abs=tol_g)
    # the pitch is seen: nose 0.49 deg down, f_x = g sin(-0.49 deg) = -0.084 m/s^2, well
    # outside the tolerance of 0
    assert f_mps2[0][0] == pytest.approx(-9.78 * math.sin(math.radians(0.49)), abs=2e-3)
