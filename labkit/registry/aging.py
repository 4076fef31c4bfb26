"""Aging rate of an estimate: the weighted least-squares slope of its value against time.

    w_i = 1 / sigma_i^2        tbar = sum w t / sum w        S_tt = sum w (t - tbar)^2
    b = sum w (t - tbar)(y - ybar) / S_tt        a = ybar - b tbar
    se_sigma(b) = 1 / sqrt(S_tt)                 (the sigmas alone)
    chi2 = sum w (y - a - b t)^2,  R = sqrt(chi2 / (n - 2))    (Birge ratio)
    se(b) = se_sigma(b) * max(1, R)

The scaling matters: a unit's turn-on to turn-on scatter is not in any one run's sigma, so the
sigmas alone would claim an aging rate far sharper than the data support. Scaling down (R < 1)
is not done: a scatter smaller than the sigmas is no evidence that the sigmas are too large.
The 95 % interval uses Student's t with n - 2 degrees of freedom when the scatter set se(b),
the normal 1.96 when the sigmas did. Without usable sigmas the fit is unweighted and se(b)
comes from the residuals alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

DAYS_PER_YEAR = 365.25
# An aging rate is a drift over weeks and months. Over a short span the slope is the turn-on to
# turn-on scatter divided by a tiny time (0.01 deg/s of scatter between two sessions two minutes
# apart reads as 2.6e3 deg/s per year), so it is reported only over a span that supports it:
# at least a week, longer than any one session with its warm-up transients, and at least three
# calibrations, the first number that can disagree with a straight line (two always fit one).
MIN_AGING_SPAN_DAYS = 7.0
MIN_AGING_CALIBRATIONS = 3
NOT_ENOUGH_SPAN = "not enough span"


@dataclass(frozen=True)
class AgingRate:
    n: int
    span_days: float
    slope_per_year: float | None          # unit of the estimate per year
    slope_se_per_year: float | None
    slope_se_sigma_only_per_year: float | None
    birge_ratio: float | None
    ci95_per_year: tuple[float, float] | None
    value_at_start: float | None          # fitted value at the first calibration
    weighted: bool
    note: str = ""
    # the fit's pivot: weighted mean time (days after the first calibration), the fitted value
    # there and its standard error (sqrt(1 / sum w), scaled like the slope's); the line's
    # standard error at t is sqrt(se_mean^2 + (se(b) (t - t_mean))^2)
    t_mean_days: float | None = None
    value_at_mean: float | None = None
    value_at_mean_se: float | None = None


def aging_rate(t_days, value, sigma=None) -> AgingRate:
    """Fit value(t) = a + b t over calibration times t_days (any origin)."""
    t = np.asarray(t_days, float) / DAYS_PER_YEAR
    y = np.asarray(value, float)
    s = None if sigma is None else np.asarray(sigma, float)
    ok = np.isfinite(t) & np.isfinite(y)
    weighted = s is not None and bool(np.all(np.isfinite(s[ok]) & (s[ok] > 0)))
    t, y = t[ok], y[ok]
    n = len(t)
    span = float(np.ptp(t) * DAYS_PER_YEAR) if n else 0.0
    empty = AgingRate(n, span, None, None, None, None, None, None, weighted)
    if n < 2 or span == 0:
        return AgingRate(**{**empty.__dict__, "note": "needs two calibrations at different times"})
    w = 1.0 / s[ok] ** 2 if weighted else np.ones(n)
    t0 = float(t.min())
    tb, yb = np.sum(w * t) / w.sum(), np.sum(w * y) / w.sum()
    stt = float(np.sum(w * (t - tb) ** 2))                       # S_tt
    b = float(np.sum(w * (t - tb) * (y - yb)) / stt)             # WLS slope
    a = yb - b * tb
    chi2 = float(np.sum(w * (y - a - b * t) ** 2))
    birge = math.sqrt(chi2 / (n - 2)) if n > 2 else None
    se_sigma = 1.0 / math.sqrt(stt) if weighted else None
    note = ""
    if weighted:
        scaled = birge is not None and birge > 1
        scale = birge if scaled else 1.0
        se = se_sigma * scale
        if n == 2:
            note = "two calibrations: the uncertainty is the sigmas' alone"
    elif birge is not None:
        scaled, se = True, birge / math.sqrt(stt)     # birge here is the residual std
        scale, birge = birge, None
        note = "unweighted (some sigma missing): uncertainty from the scatter"
    else:
        return AgingRate(n, span, b, None, None, None, None, float(a + b * t0), False,
                         "two calibrations without sigmas: no uncertainty")
    k = float(stats.t.ppf(0.975, n - 2)) if scaled else float(stats.norm.ppf(0.975))
    return AgingRate(n, span, b, se, se_sigma, birge, (b - k * se, b + k * se),
                     float(a + b * t0), weighted, note, float((tb - t0) * DAYS_PER_YEAR),
                     float(yb), float(scale / math.sqrt(w.sum())))


def supported_aging_rate(t_days, value, sigma=None, min_span_days: float = MIN_AGING_SPAN_DAYS,
                         min_n: int = MIN_AGING_CALIBRATIONS) -> AgingRate:
    """aging_rate where the calibrations span at least min_span_days and number at least
    min_n; otherwise no slope, and the note says "not enough span" and what is missing."""
    fit = aging_rate(t_days, value, sigma)
    if fit.n >= min_n and fit.span_days >= min_span_days:
        return fit
    return AgingRate(fit.n, fit.span_days, None, None, None, None, None, None, fit.weighted,
                     f"{NOT_ENOUGH_SPAN}: {fit.n} calibration(s) over {fit.span_days:.3g} days; "
                     f"aging is reported from {min_n} calibrations over {min_span_days:g} days")
