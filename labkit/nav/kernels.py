"""Compiled hot loops: the mechanization of labkit.nav.strapdown, the sigma-point filter loop and
free integration, as numba kernels over plain arrays (cache=True).

The equations are those of strapdown.nav_derivative, one state at a time; tests hold the two
implementations equal. Everything here is SI and allocation-free inside the per-sample loop.
All compiled code sits in this one file, and the Earth model is compiled from
labkit.core.earth itself (its constants and formulas, never a copy): the cache entries are keyed
on both files (labkit.core.jitcache), so an edit to either one reaches the compiled code.
"""
from __future__ import annotations

import math

import numpy as np
from numba import int64

from labkit.core import earth
from labkit.core.jitcache import tracking_njit

njit = tracking_njit(__file__, earth.__file__)

# Floating-point contraction (a*b + c -> one FMA) only: no reassociation, NaN/inf kept.
FM = {"contract"}

OM = earth.OMEGA_IE_RPS
TWO_PI = 2.0 * math.pi
INV_TWO_PI = 1.0 / TWO_PI

# The Earth model's own functions, compiled inline (labkit.core.earth writes them for this).
_gravity = njit(inline="always", error_model="numpy", fastmath=FM)(earth.gravity_from_sin2_mps2)
_radii = njit(inline="always", error_model="numpy", fastmath=FM)(earth.radii_from_sin_m)

# Status codes returned by run_filter (with the sample index).
OK = 0
FAIL_PREDICT_CHOL = 1   # (n+kappa) P not positive definite before a prediction
FAIL_UPDATE_CHOL = 2    # innovation covariance not positive definite
FAIL_NONFINITE = 3      # the state or covariance became NaN/inf


@njit(cache=True, inline="always", error_model="numpy", fastmath=FM)
def wrap(a):
    """Angle folded into [-pi, pi)."""
    return a - TWO_PI * math.floor((a + math.pi) * INV_TWO_PI)


# sin/cos by Cody-Waite reduction to [-pi/4, pi/4] and Taylor polynomials (error <= 1 ulp),
# written with selects instead of branches or library calls so that loops over points vectorise.
_PIO2_HI = 1.5707963267341256e+00
_PIO2_LO = 6.0771005065061922e-11
_TWO_OVER_PI = 2.0 / math.pi
_S1, _S2, _S3, _S4, _S5, _S6, _S7 = (
    (-1) ** k / math.factorial(2 * k + 1) for k in range(1, 8))
_C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8 = (
    (-1) ** k / math.factorial(2 * k) for k in range(1, 9))


@njit(cache=True, inline="always", error_model="numpy", fastmath=FM)
def sincos(a):
    """(sin a, cos a) for |a| < 1e6 rad."""
    k = math.floor(a * _TWO_OVER_PI + 0.5)
    r = (a - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    sp = r + r * r2 * (_S1 + r2 * (_S2 + r2 * (_S3 + r2 * (_S4 + r2 * (
        _S5 + r2 * (_S6 + r2 * _S7))))))
    cp = 1.0 + r2 * (_C1 + r2 * (_C2 + r2 * (_C3 + r2 * (_C4 + r2 * (
        _C5 + r2 * (_C6 + r2 * (_C7 + r2 * _C8)))))))
    q = int64(k) & 3                      # quadrant
    s = cp if (q & 1) else sp
    c = sp if (q & 1) else cp
    s = -s if (q & 2) else s
    c = -c if ((q + 1) & 2) else c
    return s, c


# Flat workspace for the sigma points: row r of a (15-state) block lives at WS[r * MP + p] for
# point p. One array with compile-time row offsets lets LLVM prove the rows independent and
# vectorise the loops over points (separate 2-D arrays need more alias checks than it allows).
MP = 32                      # >= 2n + 1 = 31 points
X_OFF = 0                    # rows 0..14: the points being propagated
XS_OFF = 15 * MP             # rows 0..14: RK4 stage state
K_OFF = (30 * MP, 39 * MP, 48 * MP, 57 * MP)   # RK4 slopes k1..k4, 9 rows each
WS_SIZE = 66 * MP


@njit(cache=True, inline="always", error_model="numpy", fastmath=FM)
def _deriv_point(WS, xo, do, p, gx, gy, gz, ax, ay, az):
    """dx/dt of point p (state rows at WS[xo + r*MP + p]) into WS[do + r*MP + p], r < 9.

    The equations of strapdown.nav_derivative, one state, with reciprocals taken once.
    """
    lat, h = WS[xo + p], WS[xo + 2 * MP + p]
    vn, ve, vd = WS[xo + 3 * MP + p], WS[xo + 4 * MP + p], WS[xo + 5 * MP + p]
    sl, cl = sincos(lat)
    icl = 1.0 / cl
    tl = sl * icl
    r_m, r_n = _radii(sl)
    irn = 1.0 / (r_n + h)
    irm = 1.0 / (r_m + h)
    sr, cr = sincos(WS[xo + 6 * MP + p])
    sp, cp = sincos(WS[xo + 7 * MP + p])
    sy, cy = sincos(WS[xo + 8 * MP + p])
    icp = 1.0 / cp
    # C_n^b = R1(roll) R2(pitch) R3(yaw)
    c00 = cp * cy
    c01 = cp * sy
    c02 = -sp
    c10 = sr * sp * cy - cr * sy
    c11 = sr * sp * sy + cr * cy
    c12 = sr * cp
    c20 = cr * sp * cy + sr * sy
    c21 = cr * sp * sy - sr * cy
    c22 = cr * cp
    # f^n = C_b^n (f_meas - b_a)
    fx = ax - WS[xo + 9 * MP + p]
    fy = ay - WS[xo + 10 * MP + p]
    fz = az - WS[xo + 11 * MP + p]
    fn = c00 * fx + c10 * fy + c20 * fz
    fe = c01 * fx + c11 * fy + c21 * fz
    fd = c02 * fx + c12 * fy + c22 * fz
    g = _gravity(sl * sl, h)                          # g(phi, h), thesis appendix B
    WS[do + p] = vn * irm
    WS[do + MP + p] = ve * irn * icl
    WS[do + 2 * MP + p] = -vd
    WS[do + 3 * MP + p] = fn - 2.0 * OM * ve * sl + vn * vd * irm - ve * ve * tl * irn
    WS[do + 4 * MP + p] = fe + 2.0 * OM * (vn * sl + vd * cl) + ve * vd * irn + vn * ve * tl * irn
    WS[do + 5 * MP + p] = fd - 2.0 * OM * ve * cl - ve * ve * irn - vn * vn * irm + g
    # w_in^n = w_ie^n + w_en^n; w_nb^b = (w_meas - b_g) - C_n^b w_in^n
    wn = OM * cl + ve * irn
    we = -vn * irm
    wd = -OM * sl - ve * tl * irn
    pr = gx - WS[xo + 12 * MP + p] - (c00 * wn + c01 * we + c02 * wd)
    qr = gy - WS[xo + 13 * MP + p] - (c10 * wn + c11 * we + c12 * wd)
    rr = gz - WS[xo + 14 * MP + p] - (c20 * wn + c21 * we + c22 * wd)
    u = qr * sr + rr * cr
    # Euler rates of the 3-2-1 sequence
    WS[do + 6 * MP + p] = pr + u * sp * icp
    WS[do + 7 * MP + p] = qr * cr - rr * sr
    WS[do + 8 * MP + p] = u * icp


@njit(cache=True, error_model="numpy", fastmath=FM)
def _slopes(WS, xo, do, m, gx, gy, gz, ax, ay, az):
    for p in range(m):
        _deriv_point(WS, xo, do, p, gx, gy, gz, ax, ay, az)


@njit(cache=True, error_model="numpy", fastmath=FM)
def nav_derivative(x, gyro, accel):
    """dx/dt (15,) of one state (biases constant): the compiled twin of strapdown.nav_derivative."""
    WS = np.zeros(WS_SIZE)
    for i in range(15):
        WS[X_OFF + i * MP] = x[i]
    _slopes(WS, X_OFF, K_OFF[0], 1, gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2])
    out = np.zeros(15)
    for i in range(9):
        out[i] = WS[K_OFF[0] + i * MP]
    return out


@njit(cache=True, error_model="numpy", fastmath=FM)
def rk4_points(WS, m, g0, a0, g1, a1, dt):
    """One RK4 step of dt for points 0..m-1 of the workspace, in place; inputs interpolated
    linearly between samples 0 and 1 (k1 at sample 0, k2 and k3 at the mean, k4 at sample 1).
    Bias rows are carried unchanged."""
    k1, k2, k3, k4 = K_OFF
    gmx, gmy, gmz = 0.5 * (g0[0] + g1[0]), 0.5 * (g0[1] + g1[1]), 0.5 * (g0[2] + g1[2])
    amx, amy, amz = 0.5 * (a0[0] + a1[0]), 0.5 * (a0[1] + a1[1]), 0.5 * (a0[2] + a1[2])
    hh = 0.5 * dt
    for i in range(9, 15):
        for p in range(m):
            WS[XS_OFF + i * MP + p] = WS[X_OFF + i * MP + p]
    _slopes(WS, X_OFF, k1, m, g0[0], g0[1], g0[2], a0[0], a0[1], a0[2])
    for i in range(9):
        for p in range(m):
            WS[XS_OFF + i * MP + p] = WS[X_OFF + i * MP + p] + hh * WS[k1 + i * MP + p]
    _slopes(WS, XS_OFF, k2, m, gmx, gmy, gmz, amx, amy, amz)
    for i in range(9):
        for p in range(m):
            WS[XS_OFF + i * MP + p] = WS[X_OFF + i * MP + p] + hh * WS[k2 + i * MP + p]
    _slopes(WS, XS_OFF, k3, m, gmx, gmy, gmz, amx, amy, amz)
    for i in range(9):
        for p in range(m):
            WS[XS_OFF + i * MP + p] = WS[X_OFF + i * MP + p] + dt * WS[k3 + i * MP + p]
    _slopes(WS, XS_OFF, k4, m, g1[0], g1[1], g1[2], a1[0], a1[1], a1[2])
    c = dt / 6.0
    for i in range(9):
        for p in range(m):
            WS[X_OFF + i * MP + p] += c * (WS[k1 + i * MP + p] + 2.0 * WS[k2 + i * MP + p]
                                           + 2.0 * WS[k3 + i * MP + p] + WS[k4 + i * MP + p])


@njit(cache=True, error_model="numpy", fastmath=FM)
def process_noise(x, dt_s, n, q_accel, q_gyro, q_accel_bias, q_gyro_bias, out):
    """Discrete process noise Q_d over one step, written into out[:n, :n].

    Continuous model (white noises, PSDs in SI):
      accelerometer noise n_a, PSD q_accel = VRW^2      -> dV/dt   gets -C_b^n n_a
      gyro noise n_g,          PSD q_gyro = ARW^2       -> dAtt/dt gets -E(roll, pitch) n_g
      bias drivers w_ba, w_bg, PSDs q_accel_bias, q_gyro_bias (0: constant biases)
    Q_d = int_0^dt Phi(s) G Q G^T Phi(s)^T ds, kept to the leading order of each block:
      velocity   q_accel dt I              (C_b^n q I C_n^b = q I: the noise is isotropic)
      attitude   q_gyro dt E E^T           (E evaluated at the step's starting mean)
      position   D q_accel D dt^3/3, position-velocity D q_accel dt^2/2, with
                 D = diag(1/(R_M+h), 1/((R_N+h) cos lat), -1) mapping NED metres to (lat, lon, h)
      biases     q dt I
    Dropped: the velocity-attitude term through the specific force (order g q_gyro dt^2; a
    correlation of about 0.4 dt / s between the two blocks: 0.02 at 20 Hz, 0.003 at 133 Hz).
    """
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    lat, h = x[0], x[2]
    r_m, r_n = _radii(math.sin(lat))
    d0 = 1.0 / (r_m + h)
    d1 = 1.0 / ((r_n + h) * math.cos(lat))
    d = (d0, d1, -1.0)
    for i in range(3):
        out[i, i] = d[i] * d[i] * q_accel * dt_s ** 3 / 3.0
        out[i, 3 + i] = d[i] * q_accel * dt_s ** 2 / 2.0
        out[3 + i, i] = out[i, 3 + i]
        out[3 + i, 3 + i] = q_accel * dt_s
    sr, cr = math.sin(x[6]), math.cos(x[6])
    cp = math.cos(x[7])
    tp = math.sin(x[7]) / cp
    e = ((1.0, sr * tp, cr * tp), (0.0, cr, -sr), (0.0, sr / cp, cr / cp))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += e[i][k] * e[j][k]
            out[6 + i, 6 + j] = q_gyro * dt_s * s
    if n > 9:
        for i in range(3):
            out[9 + i, 9 + i] = q_accel_bias * dt_s
            out[12 + i, 12 + i] = q_gyro_bias * dt_s


@njit(cache=True, error_model="numpy", fastmath=FM)
def cholesky(a, n, out):
    """Lower Cholesky factor of a[:n, :n] into out; False if a pivot is not positive."""
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        out[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            out[i, j] = s / d
        for i in range(j):
            out[i, j] = 0.0
    return True


@njit(cache=True, error_model="numpy", fastmath=FM)
def predict(x, P, n, kappa, g0, a0, g1, a1, dt, Q, cmask, L, A, WS, dev, devw, wts, P16, mu16):
    """Sigma-point prediction of (x, P) over dt, in place. Returns False if P is not PD.

    Sigma points chi_0 = x, chi_{+-j} = x +- column j of chol((n + kappa) P); weights
    W0 = kappa/(n+kappa), Wj = 1/(2(n+kappa)). A zero-weight centre point is not propagated.
    Means and deviations are taken as deviations d from the prior mean, wrapped where cmask is
    1 (circular states; valid while the points span less than half a turn):
    mu = sum W d, x <- x + mu, P = sum W (d - mu)(d - mu)^T + Q.
    Scratch: L, A (15, 15); WS (WS_SIZE,); dev (MP, 16) and devw (16, MP) zeroed; wts (MP,);
    P16 (16, 16); mu16 (16,).
    """
    lam = n + kappa
    w0 = kappa / lam
    wj = 0.5 / lam
    for i in range(n):
        for j in range(i + 1):
            A[i, j] = lam * P[i, j]
    if not cholesky(A, n, L):
        return False
    c = 0
    if w0 != 0.0:
        for i in range(15):
            WS[X_OFF + i * MP + c] = x[i]
        wts[c] = w0
        c += 1
    for sign in (1.0, -1.0):
        for j in range(n):
            for i in range(15):
                WS[X_OFF + i * MP + c] = x[i]
            for i in range(j, n):
                WS[X_OFF + i * MP + c] += sign * L[i, j]
            wts[c] = wj
            c += 1
    m = c
    # pad to whole SIMD vectors with copies of x (propagated, never weighted)
    m_pad = min((m + 3) // 4 * 4, MP)
    for c in range(m, m_pad):
        for i in range(15):
            WS[X_OFF + i * MP + c] = x[i]
    rk4_points(WS, m_pad, g0, a0, g1, a1, dt)
    # deviations from the prior mean, one 16-wide row per point (columns >= n stay 0)
    for c in range(m):
        for i in range(n):
            dev[c, i] = WS[X_OFF + i * MP + c] - x[i]
    for i in range(n):
        if cmask[i] != 0.0:
            for c in range(m):
                dev[c, i] = wrap(dev[c, i])
    mu = mu16
    for i in range(16):
        mu[i] = 0.0
    for c in range(m):
        w = wts[c]
        for i in range(16):
            mu[i] += w * dev[c, i]
    for i in range(n):
        x[i] += mu[i]
        if cmask[i] != 0.0:
            x[i] = wrap(x[i])
    for c in range(m):
        for i in range(16):
            dev[c, i] -= mu[i]
    # P16 = sum_c w_c e_c e_c^T = (W E)^T E as one small matrix product
    for c in range(m):
        w = wts[c]
        for i in range(16):
            devw[i, c] = w * dev[c, i]
    np.dot(devw, dev, P16)
    for i in range(n):
        for j in range(i + 1):
            P[i, j] = 0.5 * (P16[i, j] + P16[j, i]) + Q[i, j]
            P[j, i] = P[i, j]
    return True


@njit(cache=True, error_model="numpy", fastmath=FM)
def update(x, P, n, z, r_diag, cmask, y, S, Ls, T, KT, Kf, P9, Pn):
    """Linear Kalman update with H = [I_9 | 0], in place. Returns (ok, NIS).

    y = z - x[:9] (circular states wrapped), S = P[:9,:9] + R, K^T = S^-1 P[:9, :],
    x += K y, P -= K P[:9, :] (= K S K^T), kept exactly symmetric.
    P is (16, 16) with zeros beyond n. Scratch: S, Ls (9, 9); T, KT, P9 (9, 16); Kf (16, 9);
    Pn (16, 16).
    """
    for i in range(9):
        d = z[i] - x[i]
        y[i] = wrap(d) if cmask[i] != 0.0 else d
        for j in range(9):
            S[i, j] = P[i, j]
        S[i, i] += r_diag[i]
    if not cholesky(S, 9, Ls):
        return False, 0.0
    # K^T = S^-1 P[:9, :]: forward then back substitution, all 16 columns at once
    for i in range(9):
        for col in range(16):
            T[i, col] = P[i, col]
        for k in range(i):
            lik = Ls[i, k]
            for col in range(16):
                T[i, col] -= lik * T[k, col]
        inv = 1.0 / Ls[i, i]
        for col in range(16):
            T[i, col] *= inv
    for i in range(8, -1, -1):
        for col in range(16):
            KT[i, col] = T[i, col]
        for k in range(i + 1, 9):
            lki = Ls[k, i]
            for col in range(16):
                KT[i, col] -= lki * KT[k, col]
        inv = 1.0 / Ls[i, i]
        for col in range(16):
            KT[i, col] *= inv
    nis = 0.0   # y^T S^-1 y = |Ls^-1 y|^2
    u = S[0]    # S is free scratch after its factor
    for i in range(9):
        s = y[i]
        for k in range(i):
            s -= Ls[i, k] * u[k]
        u[i] = s / Ls[i, i]
        nis += u[i] * u[i]
    for k in range(9):
        yk = y[k]
        for i in range(n):
            x[i] += KT[k, i] * yk
    for i in range(n):
        if cmask[i] != 0.0:
            x[i] = wrap(x[i])
    # P <- P - K P[:9, :] (K P[:9, :] = K S K^T), one small matrix product, symmetrised
    for k in range(9):
        for j in range(16):
            P9[k, j] = P[k, j]
    for i in range(16):
        for k in range(9):
            Kf[i, k] = KT[k, i]
    np.dot(Kf, P9, Pn)
    for i in range(n):
        for j in range(i + 1):
            v = P[i, j] - 0.5 * (Pn[i, j] + Pn[j, i])
            P[i, j] = v
            P[j, i] = v
    return True, nis


@njit(cache=True, error_model="numpy", fastmath=FM)
def _finite(x, P, n):
    for i in range(15):
        if not math.isfinite(x[i]):
            return False
    for i in range(n):
        if not math.isfinite(P[i, i]):
            return False
    return True


@njit(cache=True, error_model="numpy", fastmath=FM)
def run_filter(t, gyro, accel, z, do_update, x0, P0, r_diag, n, kappa,
               q_accel, q_gyro, q_accel_bias, q_gyro_bias, circ, every):
    """The whole per-sample loop: predict to each sample, update where do_update is set.

    x0 (15,): initial state (the bias part is fixed when n == 9). P0 (n, n). circ (15,) bool.
    Posterior rows are stored every `every` samples and at the last one.
    Returns (status, index, x, P, hist_t, hist_x, hist_sd, innov_sum, innov_sq, n_upd, nis_sum).
    """
    return run_filter_held(t, gyro, accel, z, do_update, x0, P0, r_diag, n, kappa, q_accel,
                           q_gyro, q_accel_bias, q_gyro_bias, circ, every,
                           np.zeros(1, np.bool_), np.ones(1))


@njit(cache=True, error_model="numpy", fastmath=FM)
def run_filter_held(t, gyro, accel, z, do_update, x0, P0, r_diag, n, kappa,
                    q_accel, q_gyro, q_accel_bias, q_gyro_bias, circ, every, hold, r_weight):
    """run_filter with two per-sample arrays (length N, or 1 for the same value everywhere):

    hold[k]: the step into sample k holds sample k's inputs over the whole step (sample k is the
      mean over its interval: an averaged record) instead of interpolating from sample k-1.
    r_weight[k]: sample k's update stands for r_weight[k] updates of the same measurement with
      R = r_diag, made as one update with R = r_diag / r_weight[k].
    """
    N = t.shape[0]
    one_hold = hold.shape[0] == 1
    one_weight = r_weight.shape[0] == 1
    r_k = np.zeros(9)
    x = x0.copy()
    P = np.zeros((16, 16))      # padded to whole 4-wide blocks; zeros beyond n
    for i in range(n):
        for j in range(n):
            P[i, j] = P0[i, j]
    cmask = np.zeros(15)
    for i in range(15):
        cmask[i] = 1.0 if circ[i] else 0.0
    Q = np.zeros((15, 15))
    L = np.zeros((15, 15))
    A = np.zeros((15, 15))
    WS = np.zeros(WS_SIZE)
    dev = np.zeros((MP, 16))
    devw = np.zeros((16, MP))
    wts = np.zeros(MP)
    P16 = np.zeros((16, 16))
    mu16 = np.zeros(16)
    y = np.zeros(9)
    S = np.zeros((9, 9))
    Ls = np.zeros((9, 9))
    T = np.zeros((9, 16))
    KT = np.zeros((9, 16))
    Kf = np.zeros((16, 9))
    P9 = np.zeros((9, 16))
    Pn = np.zeros((16, 16))
    n_rows = (N - 1) // every + 1
    if (N - 1) % every != 0:
        n_rows += 1
    hist_t = np.zeros(n_rows)
    hist_x = np.zeros((n_rows, 15))
    hist_sd = np.zeros((n_rows, 15))
    innov_sum = np.zeros(9)
    innov_sq = np.zeros(9)
    n_upd = 0
    nis_sum = 0.0
    row = 0
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            process_noise(x, dt, n, q_accel, q_gyro, q_accel_bias, q_gyro_bias, Q)
            j = k if (hold[0] if one_hold else hold[k]) else k - 1
            if not predict(x, P, n, kappa, gyro[j], accel[j], gyro[k], accel[k], dt,
                           Q, cmask, L, A, WS, dev, devw, wts, P16, mu16):
                return (FAIL_PREDICT_CHOL, k, x, P[:15, :15].copy(), hist_t, hist_x, hist_sd,
                        innov_sum, innov_sq, n_upd, nis_sum)
            if not _finite(x, P, n):
                return (FAIL_NONFINITE, k, x, P[:15, :15].copy(), hist_t, hist_x, hist_sd,
                        innov_sum, innov_sq, n_upd, nis_sum)
        if do_update[k]:
            w = r_weight[0] if one_weight else r_weight[k]
            for i in range(9):
                r_k[i] = r_diag[i] / w
            ok, nis = update(x, P, n, z[k], r_k, cmask, y, S, Ls, T, KT, Kf, P9, Pn)
            if not ok:
                return (FAIL_UPDATE_CHOL, k, x, P[:15, :15].copy(), hist_t, hist_x, hist_sd,
                        innov_sum, innov_sq, n_upd, nis_sum)
            n_upd += 1
            nis_sum += nis
            for i in range(9):
                innov_sum[i] += y[i]
                innov_sq[i] += y[i] * y[i]
        if not _finite(x, P, n):
            return (FAIL_NONFINITE, k, x, P[:15, :15].copy(), hist_t, hist_x, hist_sd,
                    innov_sum, innov_sq, n_upd, nis_sum)
        if k % every == 0 or k == N - 1:
            hist_t[row] = t[k]
            for i in range(15):
                hist_x[row, i] = x[i]
                hist_sd[row, i] = math.sqrt(P[i, i]) if i < n else 0.0
            row += 1
    return (OK, N - 1, x, P[:15, :15].copy(), hist_t, hist_x, hist_sd, innov_sum, innov_sq,
            n_upd, nis_sum)


@njit(cache=True, error_model="numpy", fastmath=FM)
def integrate(t, gyro, accel, x0, every):
    """Free RK4 integration from x0 through every sample (biases in x0 held constant).

    Returns (x_final, hist_t, hist_x) with rows every `every` samples and at the last one.
    """
    N = t.shape[0]
    WS = np.zeros(WS_SIZE)
    for i in range(15):
        WS[X_OFF + i * MP] = x0[i]
    n_rows = (N - 1) // every + 1
    if (N - 1) % every != 0:
        n_rows += 1
    hist_t = np.zeros(n_rows)
    hist_x = np.zeros((n_rows, 15))
    row = 0
    for k in range(N):
        if k > 0:
            rk4_points(WS, 1, gyro[k - 1], accel[k - 1], gyro[k], accel[k], t[k] - t[k - 1])
        if k % every == 0 or k == N - 1:
            hist_t[row] = t[k]
            for i in range(15):
                hist_x[row, i] = WS[X_OFF + i * MP]
            row += 1
    x = np.zeros(15)
    for i in range(15):
        x[i] = WS[X_OFF + i * MP]
    return x, hist_t, hist_x


@njit(cache=True, error_model="numpy", fastmath=FM)
def earth_terms(lat_rad, h_m):
    """(g, R_M, R_N, Omega) as the compiled code has them: held to labkit.core.earth by tests."""
    r_m, r_n = _radii(math.sin(lat_rad))
    return _gravity(math.sin(lat_rad) ** 2, h_m), r_m, r_n, OM
