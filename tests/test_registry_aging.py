"""Aging rate: the weighted least-squares slope and its standard error, against injected truth.

Monte-Carlo checks use N = 4000 simulated histories (seeded). The standard deviation of a
sample standard deviation over N draws is sd / sqrt(2 (N - 1)) = 1.1 % of it, and a coverage
fraction's is sqrt(0.95 * 0.05 / N) = 0.0034; the tolerances below are 4 of those."""
import math

import numpy as np
import pytest
from scipy import stats

from labkit.registry.aging import DAYS_PER_YEAR, aging_rate

N = 4000
T_DAYS = np.array([0, 35, 90, 130, 200, 260, 330, 400, 470, 545, 600, 700], float)
SIGMA = np.array([1.0, 1.2, 0.8, 1.0, 1.5, 1.0, 0.9, 1.1, 1.0, 2.0, 1.0, 1.2]) * 1e-3
RATE = 4e-3            # per year
RATIO_TOL = 4 / math.sqrt(2 * (N - 1))
COVER_TOL = 4 * math.sqrt(0.95 * 0.05 / N)


def _fits(rng, sigma=SIGMA, extra_sd=0.0):
    y0 = 0.05 + RATE * T_DAYS / DAYS_PER_YEAR
    out = []
    for _ in range(N):
        y = y0 + sigma * rng.standard_normal(len(T_DAYS)) + extra_sd * rng.standard_normal(len(T_DAYS))
        out.append(aging_rate(T_DAYS, y, sigma))
    return out


def test_noise_free_data_give_the_slope_and_the_value_at_the_first_calibration():
    y = -0.02 + RATE * T_DAYS / DAYS_PER_YEAR
    a = aging_rate(T_DAYS + 1000.0, y, SIGMA)
    assert a.slope_per_year == pytest.approx(RATE, rel=1e-9)
    assert a.value_at_start == pytest.approx(-0.02, abs=1e-12)
    assert a.n == len(T_DAYS) and a.span_days == 700 and a.weighted


def test_with_honest_sigmas_the_slope_scatters_as_its_standard_error_says():
    fits = _fits(np.random.default_rng(11))
    b = np.array([f.slope_per_year for f in fits])
    se_sigma = fits[0].slope_se_sigma_only_per_year            # the same for every draw
    assert np.std(b, ddof=1) / se_sigma == pytest.approx(1.0, abs=RATIO_TOL)
    assert np.mean(b) == pytest.approx(RATE, abs=4 * se_sigma / math.sqrt(N))
    # scaling only ever widens: at least the normal 95 % of intervals hold the truth
    inside = np.mean([lo <= RATE <= hi for lo, hi in (f.ci95_per_year for f in fits)])
    assert inside >= 0.95 - COVER_TOL


def test_turn_on_scatter_beyond_the_sigmas_is_carried_by_the_birge_ratio():
    """Equal sigmas and a scatter of 4 sigma between calibrations: the sigmas alone would claim
    a slope sqrt(1 + 16) = 4.1 times too sharp; scaled by the Birge ratio (always > 1 here:
    chi2/dof is about 17) the standard error is the residual one, whose mean is c4 times the
    real scatter, and the t(n-2) interval holds the truth 95 % of the time, both exactly.
    Tolerance: the spread's Monte-Carlo error (1.1 %) dominates that of mean(se) (0.35 %)."""
    fits = _fits(np.random.default_rng(12), sigma=np.full(len(T_DAYS), 1e-3), extra_sd=4e-3)
    b = np.array([f.slope_per_year for f in fits])
    se = np.array([f.slope_se_per_year for f in fits])
    spread = np.std(b, ddof=1)
    assert spread / fits[0].slope_se_sigma_only_per_year > 3.5
    dof = len(T_DAYS) - 2                     # E[se] = c4 spread, c4(10 dof) = 0.975
    c4 = math.sqrt(2 / dof) * math.exp(math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2))
    assert np.mean(se) / spread == pytest.approx(c4, abs=RATIO_TOL)
    inside = np.mean([lo <= RATE <= hi for lo, hi in (f.ci95_per_year for f in fits)])
    assert inside == pytest.approx(0.95, abs=COVER_TOL)
    k = stats.t.ppf(0.975, dof)
    assert fits[0].ci95_per_year[1] - fits[0].slope_per_year == pytest.approx(k * se[0])


def test_without_sigmas_the_fit_is_unweighted_and_the_scatter_sets_the_uncertainty():
    rng = np.random.default_rng(3)
    y = 0.05 + RATE * T_DAYS / DAYS_PER_YEAR + 1e-3 * rng.standard_normal(len(T_DAYS))
    sig = SIGMA.copy()
    sig[4] = np.nan
    a = aging_rate(T_DAYS, y, sig)
    assert not a.weighted and a.birge_ratio is None and "unweighted" in a.note
    b, intercept = np.polyfit(T_DAYS / DAYS_PER_YEAR, y, 1, cov=False)
    assert a.slope_per_year == pytest.approx(b, rel=1e-9)
    _, cov = np.polyfit(T_DAYS / DAYS_PER_YEAR, y, 1, cov="unscaled")
    resid = y - np.polyval([b, intercept], T_DAYS / DAYS_PER_YEAR)
    assert a.slope_se_per_year == pytest.approx(
        math.sqrt(cov[0, 0] * np.sum(resid**2) / (len(y) - 2)), rel=1e-9)


@pytest.mark.parametrize("t, y, s, what", [
    ([10.0], [1.0], [0.1], "needs two calibrations"),
    ([10.0, 10.0], [1.0, 1.1], [0.1, 0.1], "needs two calibrations"),
    ([0.0, 100.0], [1.0, 1.1], [0.1, 0.1], "two calibrations: the uncertainty is the sigmas' alone"),
    ([0.0, 100.0], [1.0, 1.1], [math.nan, 0.1], "no uncertainty"),
])
def test_too_few_calibrations_say_what_is_missing(t, y, s, what):
    a = aging_rate(t, y, s)
    assert what in a.note
    if "needs" in what:
        assert a.slope_per_year is None
