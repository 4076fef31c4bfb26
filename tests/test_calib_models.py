"""Appendix-A tuning, the process-noise derivation, references per segment, input checks."""
import math

import numpy as np
import pytest
import scipy.linalg

from labkit.calib import models
from labkit.calib.data import CalibInput, Segment
from labkit.calib.filter import FilterConfig, calibrate
from labkit.testing.synth import make_session
from labkit.core.errors import ConfigError, LabkitError
from labkit.core import earth


def test_appendix_a_values_are_the_stated_sigmas():
    p0, r = np.array(models.P0_APPENDIX_A), np.array(models.R_APPENDIX_A)
    lat = math.radians(-23.21132308)
    r_m, _ = earth.radii_m(lat)
    assert math.sqrt(p0[0]) * r_m == pytest.approx(10.0, rel=0.01)       # 10 m
    assert math.sqrt(p0[2]) == pytest.approx(30.0)
    assert math.sqrt(p0[3]) == pytest.approx(0.1)
    assert math.degrees(math.sqrt(p0[6])) == pytest.approx(0.1, rel=1e-6)
    assert math.degrees(math.sqrt(p0[8])) == pytest.approx(0.5, rel=1e-6)
    assert math.sqrt(p0[9]) == pytest.approx(1e-3)
    assert math.degrees(math.sqrt(p0[12])) == pytest.approx(0.005, rel=1e-6)   # deg/s
    assert math.degrees(math.sqrt(r[6])) == pytest.approx(0.05, rel=1e-6)
    assert math.degrees(math.sqrt(r[8])) == pytest.approx(0.2, rel=1e-6)


def test_random_walk_units():
    # 4.5 deg/sqrt(h) is 0.075 deg/sqrt(s): PSD (0.075 deg/s)^2 per Hz
    assert models.random_walk_psd(4.5) == pytest.approx(0.075**2)
    cfg = FilterConfig()
    q_a, q_g, q_ba, q_bg = cfg.noise_psds()
    assert q_g == pytest.approx(math.radians(0.075) ** 2)
    assert q_a == pytest.approx((1.0 / 60.0) ** 2)
    assert q_ba == 0.0 and q_bg == 0.0
    cfg = FilterConfig(gyro_bias_instability_dps=0.01, bias_correlation_time_s=100.0)
    assert cfg.noise_psds()[3] == pytest.approx(2 * math.radians(0.01) ** 2 / 100.0)


def _q(x, dt, n=15, q=(2e-4, 3e-6, 1e-8, 1e-10)):
    out = np.zeros((15, 15))
    models.process_noise(x, dt, n, *q, out)
    return out[:n, :n]


def test_process_noise_blocks_level():
    x = np.zeros(15)
    x[0], x[2] = math.radians(-23.2), 641.0
    dt = 0.05
    Q = _q(x, dt)
    np.testing.assert_allclose(np.diag(Q)[3:6], 2e-4 * dt)
    np.testing.assert_allclose(Q[6:9, 6:9], 3e-6 * dt * np.eye(3), atol=1e-22)
    np.testing.assert_allclose(np.diag(Q)[9:12], 1e-8 * dt)
    np.testing.assert_allclose(np.diag(Q)[12:15], 1e-10 * dt)
    assert np.allclose(Q, Q.T)
    d = np.sqrt(np.diag(Q))
    assert np.linalg.eigvalsh(Q / np.outer(d, d)).min() > -1e-12     # PSD once scaled


def test_process_noise_position_block_is_the_integrated_double_integrator():
    """Van Loan's matrix exponential for x' = v, v' = n gives the dt^3/3, dt^2/2, dt blocks."""
    x = np.zeros(15)
    x[0], x[2] = math.radians(40.0), 100.0
    dt, q = 0.2, 2e-4
    Q = _q(x, dt, q=(q, 0.0, 0.0, 0.0))
    r_m, r_n = earth.radii_m(x[0])
    d = np.array([1 / (r_m + 100.0), 1 / ((r_n + 100.0) * math.cos(x[0])), -1.0])
    for i in range(3):
        F = np.array([[0.0, d[i]], [0.0, 0.0]])
        G = np.array([[0.0], [1.0]])
        M = np.block([[-F, G * q @ G.T], [np.zeros((2, 2)), F.T]]) * dt
        E = scipy.linalg.expm(M)
        Qd = E[2:, 2:].T @ E[:2, 2:]
        assert Q[i, i] == pytest.approx(Qd[0, 0], rel=1e-9)
        assert Q[i, 3 + i] == pytest.approx(Qd[0, 1], rel=1e-9)
        assert Q[3 + i, 3 + i] == pytest.approx(Qd[1, 1], rel=1e-9)


def test_process_noise_attitude_block_follows_euler_kinematics():
    x = np.zeros(15)
    x[6], x[7] = math.radians(30.0), math.radians(40.0)
    Q = _q(x, 1.0, q=(0.0, 1.0, 0.0, 0.0))
    sr, cr, tp, cp = math.sin(x[6]), math.cos(x[6]), math.tan(x[7]), math.cos(x[7])
    E = np.array([[1, sr * tp, cr * tp], [0, cr, -sr], [0, sr / cp, cr / cp]])
    np.testing.assert_allclose(Q[6:9, 6:9], E @ E.T, rtol=1e-12, atol=1e-15)
    Q9 = _q(x, 1.0, n=9, q=(0.0, 1.0, 5.0, 5.0))
    assert Q9.shape == (9, 9)


def test_reference_track_rate_segment_wraps_yaw():
    t = np.arange(0.0, 100.0, 0.5)
    seg = Segment("spin", "rate", 10.0, 90.0, attitude_deg=(0.0, 0.0, 170.0), yaw_rate_dps=6.0)
    data = CalibInput(t_s=t, rate_dps=np.zeros((t.size, 3)), accel_mps2=np.zeros((t.size, 3)),
                      segments=[seg])
    ref, covered = models.reference_track(data)
    assert not covered[t < 10.0].any() and covered[(t >= 10) & (t <= 90)].all()
    k = np.flatnonzero(t == 50.0)[0]
    expect = (170.0 + 6.0 * 40.0 + 180.0) % 360.0 - 180.0
    assert math.degrees(ref[k, 8]) == pytest.approx(expect)
    assert ref[k, 0] == pytest.approx(math.radians(-23.21132308))
    assert np.all(ref[:, 3:6] == 0.0)


def test_measurement_schedule_rate():
    t = np.arange(0, 20 * 133) / 133.0
    covered = np.ones(t.size, bool)
    mask = models.measurement_schedule(t, covered, 10.0)
    assert abs(int(mask.sum()) - 200) <= 1
    assert models.measurement_schedule(t, covered, None).all()
    covered[:133] = False
    assert not models.measurement_schedule(t, covered, 10.0)[:133].any()


def _good():
    return make_session(2.0, 20.0, seed=0)[0]


@pytest.mark.parametrize("mutate, text", [
    (lambda d: setattr(d, "t_s", d.t_s[::-1].copy()), "strictly increasing"),
    (lambda d: setattr(d, "rate_dps", d.rate_dps[:, :2]), "rate_dps"),
    (lambda d: d.accel_mps2.__setitem__((5, 1), np.nan), "sample 5"),
    (lambda d: setattr(d, "segments", []), "segments"),
    (lambda d: setattr(d, "segments", [Segment("x", "spin", 0.0, 1.0)]), "unknown kind"),
    (lambda d: setattr(d, "segments", [Segment("x", "static", 100.0, 200.0)]), "no sample"),
])
def test_bad_inputs_raise_labkit_errors(mutate, text):
    data = _good()
    mutate(data)
    with pytest.raises(models.CalibInputError, match=text):
        calibrate(data)


@pytest.mark.parametrize("kw, field", [
    ({"n_states": 12}, "n_states"), ({"kappa": -15.0}, "kappa"),
    ({"measurement_rate_hz": 0.0}, "measurement_rate_hz"), ({"arw_dps_rthz": -1.0}, "arw"),
    ({"p0_diag": (1.0,) * 14}, "p0_diag"), ({"engine": "gpu"}, "engine"),
])
def test_bad_config_raises_config_error(kw, field):
    with pytest.raises(ConfigError, match=field) as exc:
        calibrate(_good(), FilterConfig(**kw))
    assert isinstance(exc.value, LabkitError)


def test_config_round_trip_and_unknown_key():
    cfg = FilterConfig(n_states=9, fixed_gyro_drift_dps=(0.1, 0.2, 0.3), measurement_rate_hz=5.0)
    assert FilterConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="bogus"):
        FilterConfig.from_dict({"bogus": 1})
