"""Sigma-point prediction and linear Kalman update, in plain numpy.

This is the readable form of the filter step (thesis section 2.4.3): the compiled loop in
labkit.nav.kernels does the same arithmetic, and `run_reference` below drives it sample by
sample with the same inputs and outputs as kernels.run_filter so the two can be compared.

Sigma-point scheme: Julier's symmetric set with a free kappa,
  chi_0 = x, chi_{+-j} = x +- column j of chol((n + kappa) P),
  W_0 = kappa / (n + kappa), W_j = 1 / (2 (n + kappa)) for mean and covariance alike.
labkit uses kappa = 0 by default: every weight is then non-negative, so the predicted covariance
is a sum of outer products plus Q and cannot lose positive definiteness in exact arithmetic.
(The thesis's n + kappa = 3 gives W_0 = -4 for n = 15.)
"""
from __future__ import annotations

import numpy as np

from labkit.nav.kernels import process_noise   # compiled, callable from Python as well
from labkit.core.errors import LabkitError
from labkit.core.angles import wrap_rad
from labkit.nav import strapdown


class FilterError(LabkitError):
    """The filter's covariance stopped being positive definite or a value went non-finite."""

    def __init__(self, message: str, sample_index: int, t_s: float | None = None):
        self.sample_index, self.t_s = sample_index, t_s
        when = f"sample {sample_index}" + (f" (t = {t_s:.6f} s)" if t_s is not None else "")
        super().__init__(f"{when}: {message}")


def weights(n: int, kappa: float):
    """(Wm, Wc), each (2n+1,), of the symmetric sigma-point set."""
    lam = n + kappa
    if not lam > 0:
        raise ValueError(f"n + kappa must be > 0, got n={n}, kappa={kappa}")
    w = np.full(2 * n + 1, 0.5 / lam)
    w[0] = kappa / lam
    return w, w.copy()


def sigma_points(x, P, kappa, sample_index=-1):
    """(2n+1, n) sigma points; raises FilterError if (n+kappa) P has no Cholesky factor."""
    n = x.size
    try:
        L = np.linalg.cholesky((n + kappa) * P)
    except np.linalg.LinAlgError:
        raise FilterError("covariance is not positive definite (Cholesky failed before the"
                          " prediction)", sample_index) from None
    return np.vstack([x, x + L.T, x - L.T])


def wrapped_mean(chi, w, circ, ref=None):
    """Weighted mean; circular entries as wrapped deviations from ref (default chi[0])."""
    ref = chi[0] if ref is None else ref
    d = np.where(circ, wrap_rad(chi - ref), chi - ref)
    mean = ref + w @ d
    return np.where(circ, wrap_rad(mean), mean)


def residual(a, b, circ):
    """a - b with circular entries wrapped."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return np.where(circ, wrap_rad(d), d)


def unscented_transform(chi, wm, wc, circ, Q, ref=None):
    """Mean and covariance of propagated sigma points, plus Q."""
    x = wrapped_mean(chi, wm, circ, ref)
    d = residual(chi, x, circ)
    P = (d * wc[:, None]).T @ d + Q
    return x, 0.5 * (P + P.T)


def linear_update(x, P, z, R_diag, circ, sample_index=-1):
    """Kalman update with H = [I_9 | 0]: returns (x, P, innovation, NIS)."""
    y = residual(z, x[:9], circ[:9])
    S = P[:9, :9] + np.diag(R_diag)
    try:
        np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise FilterError("innovation covariance is not positive definite",
                          sample_index) from None
    K = np.linalg.solve(S, P[:9, :]).T
    x = x + K @ y
    x = np.where(circ, wrap_rad(x), x)
    P = P - K @ P[:9, :]
    return x, 0.5 * (P + P.T), y, float(y @ np.linalg.solve(S, y))


def propagate(chi_full, g0, a0, g1, a1, dt):
    """All sigma points (m, 15) through one RK4 step of the mechanization, in one call."""
    return strapdown.rk4_step(chi_full, g0, a0, g1, a1, dt)


def run_reference(t, gyro, accel, z, do_update, x0, P0, r_diag, n, kappa,
                  q_accel, q_gyro, q_accel_bias, q_gyro_bias, circ, every, hold=None,
                  r_weight=None):
    """numpy twin of kernels.run_filter (same arguments, same returned tuple; with hold and
    r_weight, of kernels.run_filter_held); slow."""
    hold = np.zeros(1, bool) if hold is None else np.asarray(hold, bool)
    r_weight = np.ones(1) if r_weight is None else np.asarray(r_weight, float)
    wm, wc = weights(n, kappa)
    x = x0.astype(float).copy()
    P = P0.astype(float).copy()
    N = t.size
    Qbuf = np.zeros((15, 15))
    rows = list(range(0, N, every))
    if rows[-1] != N - 1:
        rows.append(N - 1)
    hist_t = np.zeros(len(rows))
    hist_x, hist_sd = np.zeros((len(rows), 15)), np.zeros((len(rows), 15))
    innov_sum, innov_sq = np.zeros(9), np.zeros(9)
    n_upd, nis_sum, row = 0, 0.0, 0
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            process_noise(x, dt, n, q_accel, q_gyro, q_accel_bias, q_gyro_bias, Qbuf)
            chi = sigma_points(x[:n], P, kappa, k)
            full = np.tile(x, (chi.shape[0], 1))
            full[:, :n] = chi
            j = k if hold[k if hold.size > 1 else 0] else k - 1
            prop = propagate(full, gyro[j], accel[j], gyro[k], accel[k], dt)
            xn, P = unscented_transform(prop[:, :n], wm, wc, circ[:n], Qbuf[:n, :n], ref=x[:n])
            x = x.copy()
            x[:n] = xn
        if do_update[k]:
            w = r_weight[k if r_weight.size > 1 else 0]
            xn, P, y, nis = linear_update(x[:n], P, z[k], r_diag / w, circ[:n], k)
            x = x.copy()
            x[:n] = xn
            n_upd += 1
            nis_sum += nis
            innov_sum += y
            innov_sq += y * y
        if k % every == 0 or k == N - 1:
            hist_t[row] = t[k]
            hist_x[row] = x
            hist_sd[row, :n] = np.sqrt(np.diag(P))
            row += 1
    Pf = np.zeros((15, 15))
    Pf[:n, :n] = P
    return 0, N - 1, x, Pf, hist_t, hist_x, hist_sd, innov_sum, innov_sq, n_upd, nis_sum
