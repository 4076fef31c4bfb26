"""The mounting term: an IMU turned on its mount by an angle the table does not know shifts the
biases by g x tilt (and rate x tilt); the record sigma must carry it, the filter's cannot."""
import math

import numpy as np
import pytest

from labkit.calib.filter import FilterConfig, calibrate
from labkit.calib.mounting import mounting_effect, skew
from labkit.testing.synth import make_session
from labkit.core import earth

ARW, VRW = 4.5 / 60.0, 1.0 / 60.0
BA, BG = (-0.013, 0.055, -0.011), (0.17, 0.14, 0.35)
CFG = FilterConfig(accel_bias_sigma0_mps2=0.06, gyro_drift_sigma0_dps=0.5)
G = float(earth.gravity_mps2(math.radians(-23.21132308), 641.2032368))
OMEGA_DPS = math.degrees(earth.OMEGA_IE_RPS)


def _shift(a, b):
    """Bias change b - a, accel m/s^2 and gyro deg/s, as one (6,) vector."""
    return np.r_[b.accel_bias_mps2 - a.accel_bias_mps2, b.gyro_drift_dps - a.gyro_drift_dps]


def test_skew_is_the_cross_product():
    v, d = np.array([1.0, -2.0, 3.0]), np.array([0.3, 0.5, -0.7])
    np.testing.assert_allclose(skew(v) @ d, np.cross(v, d), rtol=0, atol=1e-15)


@pytest.mark.parametrize("yaw_rate_dps, attitude_deg", [(0.0, (0.0, 0.0, 0.0)),
                                                         (6.0, (0.0, 0.0, 6.0)),
                                                         (0.0, (10.0, -20.0, 130.0))])
def test_the_term_is_the_filters_response_to_an_unknown_mounting(yaw_rate_dps, attitude_deg):
    """Same noise, same biases, the IMU turned by 0.05 deg about each axis in turn: the filter's
    estimates move by J delta. What the filter keeps in its attitude instead of the biases is the
    only difference (0.07 % of g x tilt here); the tolerance is 5 % of each estimate's noise
    sigma, so a wrong or missing term (1 % of g x 0.05 deg is 0.6 noise sigma) fails."""
    kw = dict(duration_s=120.0, rate_hz=20.0, accel_bias_mps2=BA, gyro_drift_dps=BG,
              arw_dps_rthz=ARW, vrw_mps_rthz=VRW, yaw_rate_dps=yaw_rate_dps,
              attitude_deg=attitude_deg, seed=4)
    data, _ = make_session(**kw)
    base = calibrate(data, CFG)
    jac = mounting_effect(data, 0.05, 0.2).jacobian_si
    noise = np.r_[base.accel_bias_noise_sigma_mps2, base.gyro_drift_noise_sigma_dps]
    for k in range(3):
        delta = np.zeros(3)
        delta[k] = math.radians(0.05)
        moved = calibrate(make_session(**kw, mount_rad=delta)[0], CFG)
        predicted = jac @ delta
        predicted[3:] = np.rad2deg(predicted[3:])
        np.testing.assert_array_less(np.abs(_shift(base, moved) - predicted), 0.05 * noise)


def test_static_level_record_gravity_times_tilt_and_earth_rate_times_heading():
    data, _ = make_session(60.0, 20.0, BA, BG, ARW, VRW, seed=1)
    r = calibrate(data, FilterConfig(tilt_sigma_deg=0.05, heading_sigma_deg=10.0))
    tilt, heading = math.radians(0.05), math.radians(10.0)
    lat = data.site.lat_rad
    # level, x north: the x and y accelerometers see g x tilt, z nothing (first order)
    np.testing.assert_allclose(r.accel_bias_mounting_sigma_mps2, [G * tilt, G * tilt, 0.0],
                               rtol=1e-9, atol=1e-12)
    # w_ie^b = Omega (cos lat, 0, -sin lat): x sees Omega sin lat x tilt (about y), y sees
    # Omega (sin lat x tilt about x, cos lat x heading), z sees Omega cos lat x tilt (about y)
    s, c = math.sin(lat), math.cos(lat)
    expected = OMEGA_DPS * np.array([abs(s) * tilt, math.hypot(s * tilt, c * heading), c * tilt])
    np.testing.assert_allclose(r.gyro_drift_mounting_sigma_dps, expected, rtol=1e-9)
    assert r.limited_by("accel_bias") == ["mounting", "mounting", "noise"]
    assert r.limited_by("gyro_drift") == ["noise"] * 3
    assert any(n.startswith("accel bias x, y limited by the mounting") for n in r.notes)
    # the six biases' covariance: the filter's plus J S J^T, correlated through the tilt
    cov = r.bias_covariance
    np.testing.assert_allclose(np.sqrt(np.diag(cov)[:3]), r.accel_bias_sigma_mps2, rtol=1e-12)
    assert cov[0, 4] != 0.0          # accel x and gyro y share the tilt about y


def test_on_a_turning_table_the_horizontal_gyros_see_the_table_rate_times_tilt():
    data, _ = make_session(60.0, 20.0, BA, BG, ARW, VRW, yaw_rate_dps=6.0,
                           attitude_deg=(0.0, 0.0, 6.0), seed=2)
    r = calibrate(data, FilterConfig(tilt_sigma_deg=0.05, heading_sigma_deg=0.0))
    rate_tilt = 6.0 * math.radians(0.05)                        # deg/s
    # the Earth rate turns with the table and averages out of the horizontal axes
    np.testing.assert_allclose(r.gyro_drift_mounting_sigma_dps[:2], rate_tilt, rtol=0.02)
    off = calibrate(data, FilterConfig(tilt_sigma_deg=0.0, heading_sigma_deg=0.0))
    np.testing.assert_array_equal(off.accel_bias_mounting_sigma_mps2, 0.0)
    np.testing.assert_array_equal(off.accel_bias_sigma_mps2, off.accel_bias_noise_sigma_mps2)
    np.testing.assert_array_equal(off.accel_bias_mps2, r.accel_bias_mps2)   # estimates alike


def _z_scores(n_runs, tilt_sigma_deg, assumed_tilt_deg, seed):
    """z of the six biases over simulated mountings tilted N(0, tilt_sigma) unknown to the
    reference, judged with the record sigma for an assumed tilt sigma."""
    rng = np.random.default_rng(seed)
    cfg = FilterConfig(accel_bias_sigma0_mps2=0.06, gyro_drift_sigma0_dps=0.5,
                       tilt_sigma_deg=assumed_tilt_deg, heading_sigma_deg=0.0)
    z = []
    for _ in range(n_runs):
        tilt = np.r_[np.deg2rad(tilt_sigma_deg) * rng.standard_normal(2), 0.0]
        data, truth = make_session(60.0, 20.0, BA, BG, ARW, VRW, mount_rad=tilt,
                                   seed=int(rng.integers(2**31)))
        r = calibrate(data, cfg)
        z.append(np.r_[(r.accel_bias_mps2 - truth.accel_bias_mps2) / r.accel_bias_sigma_mps2,
                       (r.gyro_drift_dps - truth.gyro_drift_dps) / r.gyro_drift_sigma_dps])
    return np.array(z)


def test_with_the_tilt_sigma_stated_the_z_scores_are_honest_and_without_it_they_are_not():
    """24 mountings tilted 0.05 deg (1 sigma) about x and y. The sample std of 24 unit normals
    has a standard error of 1/sqrt(48) = 0.144: honest z scatter within 1 +- 3 x 0.144. Judged
    without the mounting term, the horizontal accelerometers scatter by
    sqrt(1 + (g x 0.05 deg / noise)^2) = 5.8 at 60 s; anything above 1.43 shows it."""
    n = 24
    honest = _z_scores(n, 0.05, 0.05, seed=3).std(axis=0)
    lo, hi = 1 - 3 / math.sqrt(2 * n), 1 + 3 / math.sqrt(2 * n)
    assert np.all(honest > lo) and np.all(honest < hi), honest
    blind = _z_scores(n, 0.05, 0.0, seed=3).std(axis=0)
    assert np.all(blind[[0, 1]] > hi), blind


def test_where_the_mounting_uncertainty_comes_from():
    from types import SimpleNamespace

    from labkit.calib.run import config_for_session, mounting_for_session
    from labkit.core.errors import ConfigError
    from labkit.core.station import load_station_text
    from labkit.procedure.schema import load_procedure_text

    station = load_station_text("mounting: {tilt_sigma_deg: 0.02, heading_sigma_deg: 1.0}\n")
    proc = "name: p\nmounting: {tilt_sigma_deg: 0.1}\nsteps:\n  - servo: on\n"
    assert load_procedure_text(proc)[0].mounting.tilt_sigma_deg == 0.1

    def session(text, st):
        return SimpleNamespace(procedure_text=text, imu=(), segments=(), station=st,
                               native_rate_hz=133.0, stream_mode="continuous",
                               meta={"nominal_rate_hz": 133.0})

    assert mounting_for_session(session("name: p\n", None)) == \
        (0.05, 0.2, "labkit default (thesis appendix A attitude sigmas)")
    assert mounting_for_session(session("name: p\n", station)) == (0.02, 1.0, "station")
    assert mounting_for_session(session(proc, station)) == \
        (0.1, 1.0, "tilt from procedure, heading from station")
    assert mounting_for_session(session(proc, station), 0.0, 0.3) == \
        (0.0, 0.3, "command line")
    assert mounting_for_session(session(proc, station), None, 0.3) == \
        (0.1, 0.3, "tilt from procedure, heading from command line")
    cfg = config_for_session(session(proc, station))
    assert (cfg.tilt_sigma_deg, cfg.heading_sigma_deg) == (0.1, 1.0)
    with pytest.raises(ConfigError, match=r"<procedure>:2: mounting.tilt_sigma_deg"):
        load_procedure_text("name: p\nmounting: {tilt_sigma_deg: -1}\nsteps:\n  - servo: on\n")
