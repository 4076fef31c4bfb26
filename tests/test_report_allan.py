"""Allan deviation and the IEEE Std 952 noise terms against synthetic noise of known size."""
import math

import numpy as np
import pytest

from labkit.report.allan import (FLICKER_FLOOR, allan_curve, allan_set, averaging_factors,
                                 local_alpha)

CI_WIDE = 0.997      # a 3-sigma interval: a failure is a real disagreement, not bad luck


def _at(curve, tau):
    i = int(np.argmin(np.abs(curve.tau_s - tau)))
    assert math.isclose(curve.tau_s[i], tau, rel_tol=1e-9)
    return i


@pytest.mark.parametrize("rate_hz", [20.0, 133.0])
def test_tau_one_second_is_on_the_curve(rate_hz):
    m = averaging_factors(int(300 * rate_hz), rate_hz)
    assert round(rate_hz) in m
    assert m[0] == 1 and m[-1] <= 300 * rate_hz / 4


@pytest.mark.parametrize("rate_hz,seed", [(133.0, 1), (20.0, 2)])
def test_angle_random_walk_of_white_noise(rate_hz, seed):
    arw_dps_rts = 4.5 / 60.0                      # 4.5 deg/sqrt(h): the data-sheet bound
    n = int(600 * rate_hz)
    y = arw_dps_rts * math.sqrt(rate_hz) * np.random.default_rng(seed).standard_normal(n)
    c = allan_curve(y, rate_hz, sensor="gyro", axis="x", unit="deg/s", ci=CI_WIDE)
    i = _at(c, 1.0)
    assert c.lo[i] <= arw_dps_rts <= c.hi[i]      # white noise: sigma(1 s) = N
    assert c.coefficients["angle_random_walk_deg_rthr"] == pytest.approx(c.adev[i] * 60.0)
    # the whole curve follows N / sqrt(tau) within its own intervals (a few points may not)
    expected = arw_dps_rts / np.sqrt(c.tau_s)
    inside = (c.lo <= expected) & (expected <= c.hi)
    assert inside.mean() > 0.9
    # white noise has no floor within the record: flagged as an upper bound
    assert c.coefficients["floor_reached"] is False


def test_velocity_random_walk_units():
    vrw = 1.0 / 60.0                              # 1 m/s/sqrt(h) in m/s/sqrt(s)
    rate_hz = 133.0
    y = vrw * math.sqrt(rate_hz) * np.random.default_rng(5).standard_normal(int(300 * rate_hz))
    c = allan_curve(y, rate_hz, sensor="accel", axis="z", unit="m/s^2", ci=CI_WIDE)
    i = _at(c, 1.0)
    assert c.lo[i] <= vrw <= c.hi[i]
    assert c.coefficients["velocity_random_walk_mps_rthr"] == pytest.approx(60 * c.adev[i])
    assert c.coefficients["bias_instability_mg"] == pytest.approx(
        c.coefficients["bias_instability_mps2"] / 9.80665e-3)


def test_rate_random_walk_of_integrated_white_noise():
    k = 2e-3                                      # (deg/s)/sqrt(s)
    rate_hz, n = 10.0, 200_000
    rng = np.random.default_rng(11)
    y = np.cumsum(k / math.sqrt(rate_hz) * rng.standard_normal(n))
    c = allan_curve(y, rate_hz, sensor="gyro", axis="z", unit="deg/s", ci=CI_WIDE)
    m = np.round(c.tau_s * rate_hz)
    expected = k * np.sqrt(c.tau_s * (2 * m ** 2 + 1) / (6 * m ** 2))   # -> K sqrt(tau / 3)
    assert ((c.lo <= expected) & (expected <= c.hi)).mean() > 0.9
    got = c.coefficients["rate_random_walk_dps_rts"]
    assert got is not None
    assert got == pytest.approx(k, rel=0.25)
    assert c.coefficients["rate_random_walk_deg_hr_rthr"] == pytest.approx(got * 3600 * 60)


def _flicker(b, rate_hz, n, rng):
    """Flicker rate noise with the IEEE 952 bias-instability PSD (B^2 / 2 pi) / f, two-sided:
    one-sided B^2 / (pi f)."""
    w = np.fft.rfft(rng.standard_normal(n))       # unit-variance white: one-sided PSD 2 / f_s
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    s1 = np.zeros_like(f)
    s1[1:] = b ** 2 / (math.pi * f[1:])
    return np.fft.irfft(w * np.sqrt(s1 * rate_hz / 2.0), n)


def test_bias_instability_of_flicker_noise():
    b = 0.01                                      # deg/s
    rate_hz, n = 10.0, 2 ** 17
    y = _flicker(b, rate_hz, n, np.random.default_rng(3))
    c = allan_curve(y, rate_hz, sensor="gyro", axis="y", unit="deg/s", ci=CI_WIDE)
    # flat floor at 0.664 B over the decades where the interval is tight
    mid = (c.tau_s > 1) & (c.tau_s < 100)
    assert np.all((c.lo[mid] <= FLICKER_FLOOR * b) & (FLICKER_FLOOR * b <= c.hi[mid]))
    lo, hi = c.coefficients["bias_instability_ci_dps"]
    assert lo <= b <= hi
    # the minimum of a noisy curve sits below its mean level; never by more than the interval
    assert 0.75 * b < c.coefficients["bias_instability_dps"] < 1.1 * b
    assert c.coefficients["bias_instability_deg_hr"] == pytest.approx(
        3600 * c.coefficients["bias_instability_dps"])


def test_local_alpha_names_the_noise_types():
    tau = np.logspace(-1, 3, 30)
    assert set(local_alpha(tau, tau ** -0.5)) == {0}      # white rate noise
    assert set(local_alpha(tau, np.ones_like(tau))) == {-1}   # flicker
    assert set(local_alpha(tau, tau ** 0.5)) == {-2}      # random walk


def test_allan_set_uses_the_actual_rate_and_copes_with_short_records():
    rate_hz = 133.3
    t = np.arange(4000) / rate_hz
    rng = np.random.default_rng(0)
    s = allan_set(t, rng.standard_normal((4000, 3)), rng.standard_normal((4000, 3)))
    assert s["rate_hz"] == pytest.approx(rate_hz)
    assert [c.axis for c in s["gyro"]] == ["x", "y", "z"]
    short = allan_set(t[:5], np.zeros((5, 3)), np.zeros((5, 3)))
    assert len(short["gyro"][0].tau_s) == 0 and "too short" in short["gyro"][0].coefficients["note"]


# -- against allantools, the oracle (a test dependency only: labkit's runtime does not need it)
def test_the_overlapping_deviation_is_allantools_oadev():
    allantools = pytest.importorskip("allantools")
    from labkit.report.allan import frequency_to_phase, overlapping_deviation

    rng = np.random.default_rng(3)
    y = 0.5 + rng.standard_normal(20_000) + np.cumsum(rng.standard_normal(20_000)) * 1e-3
    m = averaging_factors(len(y), 133.0)
    tau, ad, _, _ = allantools.oadev(y, rate=133.0, data_type="freq", taus=m / 133.0)
    assert np.allclose(tau, m / 133.0, rtol=1e-12)
    got = overlapping_deviation(frequency_to_phase(y, 133.0), m, 133.0)
    assert np.allclose(got, ad, rtol=1e-12, atol=0)


@pytest.mark.parametrize("alpha", [2, 1, 0, -1, -2])
def test_greenhall_edf_and_intervals_are_allantools(alpha):
    """Every branch of the algorithm: the direct sum (few lags, with the phase's averaging and
    without), the large-M asymptote and the rescaled sum between."""
    allantools = pytest.importorskip("allantools")
    from labkit.report.allan_edf import chi2_interval, edf_overlapping_allan

    cases = [(n, m) for n in (12, 40, 400, 5000, 80_000)
             for m in (1, 2, 5, 20, 33, 34, 50, 133, 1000, n // 4, n // 3) if 1 <= m and 2 * m < n]
    for n, m in cases:
        try:
            want = allantools.edf_greenhall(alpha=alpha, d=2, m=m, N=n + 1, overlapping=True)
        except NotImplementedError:          # white phase at r <= 2: not in the oracle
            continue
        assert edf_overlapping_allan(alpha, m, n + 1) == pytest.approx(want, rel=1e-12), (n, m)
    for ci in (0.683, 0.95, CI_WIDE):
        for edf in (1.2, 7.0, 350.0):
            want = allantools.confidence_interval(2.5, edf, ci)
            assert np.allclose(chi2_interval(2.5, edf, ci), want, rtol=1e-12)
