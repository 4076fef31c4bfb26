"""The synthetic records carry the truth they claim: biases, noise density, reference motion."""
import math

import numpy as np
import pytest

from labkit.testing.synth import make_session, random_biases
from labkit.core import earth


def test_static_record_has_the_injected_biases_and_noise_density():
    rate, T = 133.0, 60.0
    ba, bg = (0.01, -0.02, 0.03), (0.1, -0.2, 0.3)
    data, truth = make_session(T, rate, ba, bg, arw_dps_rthz=0.075, vrw_mps_rthz=1 / 60, seed=1)
    n = data.t_s.size
    assert n == int(T * rate) + 1 and data.nominal_rate_hz == rate
    assert np.allclose(np.diff(data.t_s), 1 / rate)
    g = earth.gravity_mps2(math.radians(data.site.latitude_deg), data.site.height_m)
    f_true = np.array([0.0, 0.0, -g])
    w_true = np.rad2deg(earth.earth_rate_ned_rps(math.radians(data.site.latitude_deg)))
    acc_err = data.accel_mps2 - f_true
    gyr_err = data.rate_dps - w_true
    sd_a, sd_g = (1 / 60) * math.sqrt(rate), 0.075 * math.sqrt(rate)
    np.testing.assert_allclose(acc_err.mean(0), ba, atol=4 * sd_a / math.sqrt(n))
    np.testing.assert_allclose(gyr_err.mean(0), bg, atol=4 * sd_g / math.sqrt(n))
    np.testing.assert_allclose(acc_err.std(0), sd_a, rtol=0.03)
    np.testing.assert_allclose(gyr_err.std(0), sd_g, rtol=0.03)
    assert truth.arw_dps_rthz == 0.075
    seg = data.segments[0]
    assert seg.kind == "static" and seg.t_start_s == data.t_s[0] and seg.t_end_s == data.t_s[-1]


def test_yaw_rate_record():
    data, _ = make_session(10.0, 20.0, yaw_rate_dps=6.0, attitude_deg=(0, 0, 6.0),
                           arw_dps_rthz=0.0, vrw_mps_rthz=0.0)
    seg = data.segments[0]
    assert seg.kind == "rate" and seg.yaw_rate_dps == 6.0 and seg.attitude_deg == (0, 0, 6.0)
    lat = math.radians(data.site.latitude_deg)
    # level and turning about the vertical: z gyro = yaw rate + down Earth rate (-Omega sin lat)
    expect_z = 6.0 - math.degrees(earth.OMEGA_IE_RPS) * math.sin(lat)
    np.testing.assert_allclose(data.rate_dps[:, 2], expect_z, rtol=1e-12)


def test_random_biases_are_seeded():
    a1, g1 = random_biases(np.random.default_rng(3), 0.06, 0.5)
    a2, g2 = random_biases(np.random.default_rng(3), 0.06, 0.5)
    assert np.array_equal(a1, a2) and np.array_equal(g1, g2) and a1.shape == (3,)
    with pytest.raises(AssertionError):
        np.testing.assert_array_equal(a1, random_biases(np.random.default_rng(4), 0.06, 0.5)[0])
