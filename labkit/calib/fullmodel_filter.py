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
from scipy.linalg import cho_factor, cho_solve

from labkit.calib import fullmodel as fm
from labkit.calib.batch import NoiseConfig, white_psd
from labkit.calib.data import CalibInput
from labkit.calib.fullmodel_result import FullModel
from labkit.nav import spkf

# Prior 1-sigma: twice the typical (data-sheet) size of each parameter; the mounting to about
# half a degree of the station's (pass the station's misalignment as `base` when it is larger).
PRIOR_SIGMA = 2.0 * fm.TYPICAL
PRIOR_SIGMA[fm.group_slice("mounting")] = 0.01


def _measure(chi, scale, p_full, idx, gch, mom1):
    """Predicted block mean of every sigma point (states in prior-sigma units): the sensor model
    plus the wander states of the channels gch."""
    n_p = idx.size
    x = chi * scale
    pts = np.repeat(p_full[None, :], chi.shape[0], 0)
    pts[:, idx] = x[:, :n_p]
    z = fm.predict(pts, mom1)[:, 0, :]
    z[:, gch] += x[:, n_p:]
    return z


def _linearise(m, pm, h, kappa, k):
    """Statistical linear regression of h over the sigma points of N(m, pm): z ~ A x + b + e,
    Cov e = omega."""
    wm, wc = spkf.weights(m.size, kappa)
    chi = spkf.sigma_points(m, pm, kappa, k)
    zj = h(chi)
    z_hat = wm @ zj
    dz, dx = zj - z_hat, chi - m
    c = (dx * wc[:, None]).T @ dz
    a = cho_solve(cho_factor(pm, lower=True), c).T
    omega = (dz * wc[:, None]).T @ dz - a @ pm @ a.T
    return a, z_hat - a @ m, 0.5 * (omega + omega.T)


def _update(x, P, z, r, h, kappa, k, t_s):
    """The sigma-point update, written as the statistical linearisation it amounts to, in
    Joseph form (the covariance stays symmetric positive definite)."""
    a, b, omega = _linearise(x, P, h, kappa, k)
    S = a @ P @ a.T + omega + r
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise spkf.FilterError("innovation covariance is not positive definite", k, t_s) from None
    K = np.linalg.solve(L.T, np.linalg.solve(L, a @ P)).T
    ika = np.eye(x.size) - K @ a
    P = ika @ P @ ika.T + K @ (omega + r) @ K.T
    return x + K @ (z - a @ x - b), 0.5 * (P + P.T)


def fit(data: CalibInput, groups=fm.FULL_GROUPS, noise: NoiseConfig = NoiseConfig(),
        mounting=None, base=None, psd=None, prior_sigma=None, kappa: float = 0.0,
        passes: int = 2) -> FullModel:
    """The filter over the blocks in time order; the result's covariance is the filter's.

    Early in a record some parameters are not yet seen (a tilt about the axis that points up
    changes the readings only to second order) and the sigma points spread them over the prior:
    the unscented mean then carries g sigma^2 / 2 of cosine into the parameters that are seen,
    a bias that later blocks do not undo (about 1 sigma of the x scale factor on the six-position
    test with a 2 deg mounting prior). A second pass starts from the first pass's estimate with
    a prior of min(prior, 10 x its sigma), so that the sigma points sit near the solution from
    the first block; the first pass's information counts again at 1 % (sigmas about 0.5 %
    optimistic). On the six-position test this halves the difference from the batch estimate, to
    about 0.25 sigma: what remains is the wander inside each 90 s segment, which the filter sees
    block by block and the segment means average away. passes=1 is the plain filter."""
    if passes < 1:
        raise fm.FullModelError("passes must be >= 1")
    first = _one_pass(data, groups, noise, mounting, base, psd, prior_sigma, kappa)
    for _ in range(passes - 1):
        prior = PRIOR_SIGMA.copy() if prior_sigma is None else np.array(prior_sigma, float)
        prior[first.estimated] = np.minimum(prior[first.estimated], 10.0 * np.sqrt(
            np.diag(first.covariance)))
        first = _one_pass(data, groups, noise, mounting, first.params, first.white_psd, prior,
                          kappa)
    return first


def _one_pass(data, groups, noise, mounting, base, psd, prior_sigma, kappa) -> FullModel:
    idx = fm.param_index(groups)
    n_p = idx.size
    mom = fm.interval_moments(data, noise.block_s, mounting)
    z_all = fm.interval_means(data, mom)
    psd = white_psd(data, noise.block_s, mounting) if psd is None else np.asarray(psd, float)
    gm_sd, tau = noise.gm_sigma(), noise.bias_correlation_time_s
    p_full = np.zeros(fm.N_PARAMS) if base is None else np.array(base, float)
    prior = PRIOR_SIGMA if prior_sigma is None else np.asarray(prior_sigma, float)
    # The state is kept in units of its prior sigma: parameters span eight decades in SI, and a
    # covariance scaled to ones loses nothing to rounding in the update.
    gch = np.flatnonzero(gm_sd > 0)                 # channels with a wander state
    scale = np.concatenate([prior[idx], gm_sd[gch]])
    x = np.concatenate([p_full[idx], np.zeros(gch.size)]) / scale
    P = np.eye(x.size)
    mid = 0.5 * (mom.t_start_s + mom.t_end_s)
    for k in range(len(mom)):
        if k:
            # x_gm(k) = phi x_gm(k-1) + w, Var w = sigma^2 (1 - phi^2): exact for the block times
            phi = math.exp(-(mid[k] - mid[k - 1]) / tau)
            x[n_p:] *= phi
            P[n_p:, :] *= phi
            P[:, n_p:] *= phi
            P[n_p:, n_p:] += np.eye(gch.size) * (1.0 - phi ** 2)
        x, P = _update(x, P, z_all[k], np.diag(psd / mom.duration_s[k]),
                       lambda chi, k=k: _measure(chi, scale, p_full, idx, gch, mom.take(k)), kappa, k,
                       float(mom.t_start_s[k]))
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise spkf.FilterError("state or covariance became non-finite", k,
                                   float(mom.t_start_s[k]))
    p_full[idx] = x[:n_p] * scale[:n_p]
    cov = P[:n_p, :n_p] * np.outer(scale[:n_p], scale[:n_p])
    return FullModel(params=p_full, estimated=idx, covariance=cov,
                     method="filter", white_psd=psd, n_segments=len(data.segments))
