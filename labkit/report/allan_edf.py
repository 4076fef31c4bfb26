"""Equivalent degrees of freedom of the overlapping Allan variance and its chi-square interval.

Greenhall and Riley, "Uncertainty of stability variances based on finite differences" (35th
PTTI meeting, 2003): the estimator is a mean of M squared second differences of the phase; its
EDF is 2 E[est]^2 / Var[est], which for Gaussian power-law noise is a sum over the squared
correlation of those differences at each lag. Here for the Allan variance (d = 2), fully
overlapped (stride factor S = m) and unmodified (filter factor F = m), noise types
alpha = +2 ... -2 (frequency PSD ~ f^alpha), as labkit's curves read them from the local slope.
Past J_MAX lags the sum is replaced by the paper's large-M asymptote (its Tables 2 and 3).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats

D = 2                    # the Allan variance: second differences of the phase
J_MAX = 100              # lags summed directly; beyond, the asymptote
# Greenhall & Riley Table 2, d = 2 (F = infinity): 1/edf ~ (a0 - a1 / r) / r
_TABLE2 = {1: (790.0, 410.0), 0: (2.0 / 3.0, 1.0 / 3.0), -1: (0.852, 0.375), -2: (1.079, 0.368)}
_TABLE3 = (15.23, 12.0)  # Table 3, alpha = +1, d = 2: sz(0, m) ~ b0 + b1 ln m


def _sw(t: np.ndarray, alpha: int) -> np.ndarray:
    """Generalized autocovariance of the integrated phase for power-law noise (Greenhall eq. 7),
    up to a constant factor (it cancels in every ratio below); 0 ln 0 = 0."""
    a = np.abs(t)
    power = 3 - alpha                          # |t|^(3 - alpha), times ln|t| for odd alpha
    if alpha % 2 == 0:
        return a ** power
    return a ** power * np.log(np.where(a > 0, a, 1.0))


def _sx(t: np.ndarray, f: float, alpha: int) -> np.ndarray:
    """Autocovariance of the phase averaged over 1/F of tau (eq. 8); sampled phase at F = inf."""
    if math.isinf(f):
        return _sw(t, alpha + 2)
    return f * f * (2.0 * _sw(t, alpha) - _sw(t - 1.0 / f, alpha) - _sw(t + 1.0 / f, alpha))


def _sz(t, f: float, alpha: int) -> np.ndarray:
    """Autocovariance of the second difference at lag t (in units of tau) (eq. 9, d = 2)."""
    t = np.asarray(t, float)
    return (6.0 * _sx(t, f, alpha) - 4.0 * (_sx(t - 1.0, f, alpha) + _sx(t + 1.0, f, alpha))
            + _sx(t - 2.0, f, alpha) + _sx(t + 2.0, f, alpha))


def _basic_sum(j: int, m_terms: float, s: float, f: float, alpha: int) -> float:
    """sz(0)^2 + (1 - J/M) sz(J/S)^2 + 2 sum_{k<J} (1 - k/M) sz(k/S)^2 (eq. 10)."""
    k = np.arange(1, int(j))
    inner = 2.0 * np.sum((1.0 - k / m_terms) * _sz(k / s, f, alpha) ** 2)
    return float(_sz(0.0, f, alpha) ** 2 + (1.0 - j / m_terms) * _sz(j / s, f, alpha) ** 2 + inner)


def edf_overlapping_allan(alpha: int, m: int, n_phase: int) -> float:
    """EDF of the overlapping Allan variance at averaging factor m over n_phase phase points
    (n frequency samples give n + 1), for the noise type alpha in -2..2."""
    alpha, m = int(alpha), int(m)
    if not -2 <= alpha <= 2:
        raise ValueError(f"noise type alpha={alpha}: expected -2 ... 2")
    terms = n_phase - 2 * m                    # M = 1 + floor(S (N - L) / m), L = 1 + 2 m
    if terms < 1:
        raise ValueError(f"m={m}: needs more than {2 * m} phase points, got {n_phase}")
    j = min(terms, (D + 1) * m)
    r = terms / m
    if alpha == 2:                             # white phase: a closed form (Greenhall case 4)
        if math.ceil(r) <= D:
            return 1.0 / (_basic_sum(j, terms, m, m, 2) / (terms * _sz(0.0, m, 2) ** 2))
        a0 = math.comb(4 * D, 2 * D) / math.comb(2 * D, D) ** 2
        return 1.0 / ((a0 - D / 2.0 / r) / terms)
    if alpha == 1:                             # flicker phase: sz(0) grows as ln m
        b0, b1 = _TABLE3
        if j <= J_MAX:
            inv = _basic_sum(j, terms, m, m, 1) / (terms * _sz(0.0, m, 1) ** 2)
        elif r > D + 1:
            a0, a1 = _TABLE2[1]
            inv = (a0 - a1 / r) / (r * (b0 + b1 * math.log(m)) ** 2)
        else:
            m_eff = J_MAX / r
            inv = _basic_sum(J_MAX, J_MAX, m_eff, m_eff, 1) / (J_MAX * (b0 + b1 * math.log(m)) ** 2)
        return 1.0 / inv
    if j <= J_MAX:                             # alpha <= 0: the phase's averaging hardly matters
        f = m if (D + 1) * m <= J_MAX else math.inf
        inv = _basic_sum(j, terms, m, f, alpha) / (terms * _sz(0.0, f, alpha) ** 2)
    elif r > D + 1:
        a0, a1 = _TABLE2[alpha]
        inv = (a0 - a1 / r) / r
    else:
        m_eff = J_MAX / r
        inv = (_basic_sum(J_MAX, J_MAX, m_eff, math.inf, alpha)
               / (J_MAX * _sz(0.0, math.inf, alpha) ** 2))
    return 1.0 / inv


def chi2_interval(dev, edf, ci: float):
    """(low, high) deviations of a chi-square interval at confidence ci (NIST SP 1065 eq. 45):
    sigma^2 edf / chi2(1 - p) <= sigma_true^2 <= sigma^2 edf / chi2(p), p = (1 - ci) / 2."""
    p = min(abs(ci), abs(ci - 1.0)) / 2.0
    dev, edf = np.asarray(dev, float), np.asarray(edf, float)
    return (dev * np.sqrt(edf / stats.chi2.ppf(1.0 - p, edf)),
            dev * np.sqrt(edf / stats.chi2.ppf(p, edf)))
