"""Batch least squares of the full model over segment means, with a full noise covariance.

Noise of a segment mean, per channel (independent between channels):
  white:  q / T_i, q the white-noise PSD estimated from the data (Allan variance at the block
          length of consecutive block means, after removing the nominal model's prediction);
  bias instability: a first-order Gauss-Markov process (sigma, tau) averaged over each segment,
          correlated between segments: Cov_ij = sigma^2 / (T_i T_j) * int_i int_j exp(-|t-s|/tau).
          Its Allan deviation peaks at 0.62 sigma at 1.9 tau: the bias-instability floor.
The estimate minimises r^T Sigma^-1 r by Gauss-Newton (the model is close to linear); its
covariance is (J^T Sigma^-1 J)^-1, which for this Gaussian model is also the Cramer-Rao bound on
segment means.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps
from scipy.linalg import cho_factor, solve_triangular

from labkit.calib import fullmodel as fm
from labkit.calib.data import CalibInput
from labkit.calib.fullmodel_result import FullModel


@dataclass(frozen=True)
class NoiseConfig:
    """Bias instability (Gauss-Markov 1-sigma and correlation time): not on the data sheet, labkit's
    assumption by default; set it from an Allan analysis of the unit. block_s: the block length
    the white noise is measured at (and the filter's update interval)."""

    accel_bias_instability_mps2: float = 5e-4
    gyro_bias_instability_dps: float = 0.01
    bias_correlation_time_s: float = 100.0
    block_s: float = 1.0

    def gm_sigma(self) -> np.ndarray:
        return np.array([self.accel_bias_instability_mps2] * 3
                        + [math.radians(self.gyro_bias_instability_dps)] * 3)


def white_psd(data: CalibInput, block_s: float = 1.0, mounting=None) -> np.ndarray:
    """(6,) white-noise PSD per channel from consecutive block means inside segments.

    Var(m_k - m_(k+1)) = q (1/T_k + 1/T_(k+1)) for white noise; the nominal model's prediction is
    removed first so that a rotating earth-rate component does not count as noise."""
    mom = fm.interval_moments(data, block_s, mounting)
    r = fm.interval_means(data, mom) - fm.predict(np.zeros(fm.N_PARAMS), mom)
    same = np.array([a == b for a, b in zip(mom.labels[:-1], mom.labels[1:])])
    if not same.any():
        raise fm.FullModelError(f"segments shorter than two {block_s:g} s blocks: the white noise"
                                " cannot be measured")
    d = np.diff(r, axis=0)[same]
    inv_t = (1.0 / mom.duration_s[:-1] + 1.0 / mom.duration_s[1:])[same]
    return np.mean(d ** 2 / inv_t[:, None], axis=0)


def gm_covariance(t0, t1, sigma: float, tau: float) -> np.ndarray:
    """Covariance of the interval means of a Gauss-Markov process (intervals [t0, t1))."""
    a, b = np.asarray(t0, float), np.asarray(t1, float)
    ti = b - a
    # disjoint i before j: tau^2 (e^-(a_j-b_i) - e^-(b_j-b_i) - e^-(a_j-a_i) + e^-(b_j-a_i)) / tau
    e = lambda x: np.exp(-np.abs(x) / tau)                                     # noqa: E731
    aj, ai, bj, bi = a[None, :], a[:, None], b[None, :], b[:, None]
    k = tau ** 2 * (e(aj - bi) - e(bj - bi) - e(aj - ai) + e(bj - ai))
    k = np.where(ai < aj, k, k.T)
    # same interval: 2 tau (T - tau (1 - e^-T/tau))
    np.fill_diagonal(k, 2.0 * tau * (ti - tau * (1.0 - np.exp(-ti / tau))))
    return sigma ** 2 * k / np.outer(ti, ti)


def mean_covariances(mom: fm.Moments, psd, gm_sigma, tau: float) -> list[np.ndarray]:
    """Per channel (6), the covariance of the interval means."""
    out = []
    for c in range(6):
        cov = np.diag(psd[c] / mom.duration_s)
        if gm_sigma[c] > 0:
            cov = cov + gm_covariance(mom.t_start_s, mom.t_end_s, gm_sigma[c], tau)
        out.append(cov)
    return out


def _whiteners(covs):
    return [cho_factor(c, lower=True)[0] for c in covs]


def _whiten(chols, x):
    """x (n, 6, ...) -> stacked L_c^-1 x[:, c] for each channel."""
    return np.concatenate([solve_triangular(np.tril(ch), x[:, c], lower=True)
                           for c, ch in enumerate(chols)], 0)


def information(p, mom: fm.Moments, idx, covs) -> np.ndarray:
    """Fisher information J^T Sigma^-1 J of the estimated parameters at p."""
    chols = _whiteners(covs)
    jw = _whiten(chols, fm.jacobian(p, mom, idx).reshape(len(mom), 6, -1))
    return jw.T @ jw


def _unobservable(jw, idx, tol=1e-9):
    scale = np.linalg.norm(jw, axis=0)
    if np.any(scale == 0):
        return fm.NAMES[idx[int(np.argmin(scale))]]
    _, s, vt = np.linalg.svd(jw / scale, full_matrices=False)
    if s[-1] / s[0] < tol:
        return fm.NAMES[idx[int(np.argmax(np.abs(vt[-1])))]]
    return None


def fit(data: CalibInput, groups=fm.FULL_GROUPS, noise: NoiseConfig = NoiseConfig(),
        mounting=None, base=None, psd=None, max_iter: int = 20) -> FullModel:
    """Gauss-Newton over the segment means. base: the values of groups not estimated (default 0);
    psd: white-noise PSD per channel (default: measured from the data)."""
    idx = fm.param_index(groups)
    mom = fm.interval_moments(data, None, mounting)
    y = fm.interval_means(data, mom)
    psd = white_psd(data, noise.block_s, mounting) if psd is None else np.asarray(psd, float)
    covs = mean_covariances(mom, psd, noise.gm_sigma(), noise.bias_correlation_time_s)
    chols = _whiteners(covs)
    p = np.zeros(fm.N_PARAMS) if base is None else np.array(base, float)
    for _ in range(max_iter):
        r = _whiten(chols, (y - fm.predict(p, mom))[:, :, None])[:, 0]
        jw = _whiten(chols, fm.jacobian(p, mom, idx).reshape(len(mom), 6, -1))
        bad = _unobservable(jw, idx)
        if bad is not None:
            raise fm.FullModelError(f"{bad} is not observable with these segments (rank-deficient "
                                    "design): add orientations or rates, or estimate fewer groups")
        scale = np.linalg.norm(jw, axis=0)
        dp = np.linalg.lstsq(jw / scale, r, rcond=None)[0] / scale
        p[idx] += dp
        if np.all(np.abs(dp) < 1e-10 * fm.TYPICAL[idx]):
            break
    r = _whiten(chols, (y - fm.predict(p, mom))[:, :, None])[:, 0]
    jw = _whiten(chols, fm.jacobian(p, mom, idx).reshape(len(mom), 6, -1))
    scale = np.linalg.norm(jw, axis=0)
    js = jw / scale
    cov = np.linalg.inv(js.T @ js) / np.outer(scale, scale)
    cov = 0.5 * (cov + cov.T)
    sv = np.linalg.svd(js, compute_uv=False)
    test = record_test(y - fm.predict(p, mom), fm.jacobian(p, mom, idx), covs, cov, mom.labels)
    return FullModel(params=p, estimated=idx, covariance=cov, method="batch",
                     white_psd=psd, n_segments=len(data.segments), chi2=float(r @ r),
                     dof=int(r.size - idx.size), condition=float(sv[0] / sv[-1]),
                     record_test=test)


RECORD_TEST_ALPHA = 0.01          # the chance a consistent session flags any record at all


def record_test(resid, jac, covs, cov_p, labels) -> dict:
    """Record by record: is each record's mean consistent with the fitted model?

    The residual of a least-squares fit has covariance Sigma - J C J^T (C the parameters'
    covariance); each of a record's six residuals over its own standard deviation is N(0, 1)
    when the model and the noise are right, so their sum of squares is about chi-square(6).
    A record is flagged when its p-value is below RECORD_TEST_ALPHA / (number of records)."""
    n = len(labels)
    sigma = np.zeros((6 * n, 6 * n))
    for c in range(6):
        sigma[c::6, c::6] = covs[c]
    sr = sigma - jac @ cov_p @ jac.T
    sd = np.sqrt(np.clip(np.diag(sr), 1e-300, None)).reshape(n, 6)
    z = np.asarray(resid).reshape(n, 6) / sd
    chi2 = (z ** 2).sum(1)
    p = sps.chi2.sf(chi2, 6)
    limit = RECORD_TEST_ALPHA / max(n, 1)
    return {"labels": list(labels), "z": z, "chi2": chi2, "dof": 6, "p_value": p,
            "p_limit": limit, "flagged": [lab for lab, pv in zip(labels, p) if pv < limit],
            "channels": ["accel x", "accel y", "accel z", "gyro x", "gyro y", "gyro z"],
            "unit": "sigma (standardised residual of the record mean)"}


def cramer_rao(p_true, data: CalibInput, groups, psd_true, noise: NoiseConfig, mounting=None,
               block_s: float | None = 1.0) -> np.ndarray:
    """Cramer-Rao covariance of the estimated groups at the true parameters and true noise, for
    the data as blocks of block_s (close to the full per-sample information: white noise is
    sufficient-averaged, the Gauss-Markov wander is seen block by block)."""
    idx = fm.param_index(groups)
    mom = fm.interval_moments(data, block_s, mounting)
    covs = mean_covariances(mom, np.asarray(psd_true, float), noise.gm_sigma(),
                            noise.bias_correlation_time_s)
    return np.linalg.inv(information(np.asarray(p_true, float), mom, idx, covs))
