"""Sigma-point filter of the full model: the state augmented with every model parameter.

State: the estimated parameters (constant) and one first-order Gauss-Markov bias wander per
channel (accel x y z, gyro x y z). Measurement: the mean of each block of about block_s seconds
inside a segment, predicted by the sensor model at the table's known motion plus the wander.
The prediction is linear (x_gm <- phi x_gm, phi = exp(-dt / tau), Q = sigma^2 (1 - phi^2)), so it
is done exactly; the update is the sigma-point one (the model is non-linear in the parameters:
products of scale and misalignment, the mounting rotation, the quadratic terms), with the same
symmetric Julier set and kappa = 0 default as labkit.nav.spkf and the same guards.
"""
from __future__ import annotations

import math

import numpy as np

from labkit.calib import fullmodel as fm
from labkit.calib.batch import NoiseConfig, white_psd
from labkit.calib.data import CalibInput
from labkit.calib.fullmodel_result import FullModel
from labkit.nav import spkf

# Prior 1-sigma: twice the typical (data-sheet) size of each parameter.
PRIOR_SIGMA = 2.0 * fm.TYPICAL


def fit(data: CalibInput, groups=fm.FULL_GROUPS, noise: NoiseConfig = NoiseConfig(),
        mounting=None, base=None, psd=None, prior_sigma=None, kappa: float = 0.0) -> FullModel:
    """One pass over the blocks in time order; the result's covariance is the filter's."""
    idx = fm.param_index(groups)
    n_p = idx.size
    n = n_p + 6
    mom = fm.interval_moments(data, noise.block_s, mounting)
    z_all = fm.interval_means(data, mom)
    psd = white_psd(data, noise.block_s, mounting) if psd is None else np.asarray(psd, float)
    gm_sd, tau = noise.gm_sigma(), noise.bias_correlation_time_s
    p_full = np.zeros(fm.N_PARAMS) if base is None else np.array(base, float)
    x = np.concatenate([p_full[idx], np.zeros(6)])
    prior = PRIOR_SIGMA if prior_sigma is None else np.asarray(prior_sigma, float)
    P = np.diag(np.concatenate([prior[idx] ** 2, gm_sd ** 2]))
    wm, wc = spkf.weights(n, kappa)
    mid = 0.5 * (mom.t_start_s + mom.t_end_s)
    for k in range(len(mom)):
        if k:
            # x_gm(k) = phi x_gm(k-1) + w, Var w = sigma^2 (1 - phi^2): exact for the block times
            phi = math.exp(-(mid[k] - mid[k - 1]) / tau)
            x[n_p:] *= phi
            P[n_p:, :] *= phi
            P[:, n_p:] *= phi
            P[n_p:, n_p:] += np.diag(gm_sd ** 2 * (1.0 - phi ** 2))
        chi = spkf.sigma_points(x, P, kappa, k)
        pts = np.repeat(p_full[None, :], chi.shape[0], 0)
        pts[:, idx] = chi[:, :n_p]
        zj = fm.predict(pts, mom.take(k))[:, 0, :] + chi[:, n_p:]
        z_hat = wm @ zj
        dz = zj - z_hat
        dx = chi - x
        S = (dz * wc[:, None]).T @ dz + np.diag(psd / mom.duration_s[k])
        C = (dx * wc[:, None]).T @ dz
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise spkf.FilterError("innovation covariance is not positive definite", k,
                                   float(mom.t_start_s[k])) from None
        K = np.linalg.solve(L.T, np.linalg.solve(L, C.T)).T
        x = x + K @ (z_all[k] - z_hat)
        P = P - K @ S @ K.T
        P = 0.5 * (P + P.T)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise spkf.FilterError("state or covariance became non-finite", k,
                                   float(mom.t_start_s[k]))
    p_full[idx] = x[:n_p]
    return FullModel(params=p_full, estimated=idx, covariance=P[:n_p, :n_p].copy(),
                     method="filter", white_psd=psd, n_segments=len(data.segments))
