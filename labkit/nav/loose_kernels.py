"""Compiled loop of the loosely coupled IMU/GPS filter (numba), built on labkit.nav.kernels.

State: the 15 of calibration (lat, lon, h, V_NED, roll, pitch, yaw, b_a, b_g) plus u (10): the
receiver's time-correlated errors as unit first-order Gauss-Markov processes, a slow position
error N, E, D (correlation time tau[0:3]), the velocity error N, E, D (tau[3:6]; 0: none), a
fast position error N, E, D (multipath: tau[7:10]); and the yaw of the IMU case against the
car's axis m (u[6], rad, constant: tau[6] = inf): 25 in all, covariance P (25, 25).

Prediction, per IMU interval: the 15 navigation states by kernels.predict (the calibration's
sigma-point step through the RK4 mechanization, unchanged); u linearly, u_i <- phi_i u_i,
P_uu <- Phi P_uu Phi + (I - Phi^2) (phi_i = exp(-dt / tau_i)); their cross-covariance through the
sigma points' statistical linearisation of the mechanization, F = 0.5 D L^-1 (D: propagated
plus-minus point differences, L: the Cholesky factor the points were drawn from), so that
P_xu <- F P_xu Phi. This is the unscented transform with u as a linear substructure: u never
enters the mechanization, so its sigma points would only carry the centre along.

Update, per GPS epoch (predicted to the epoch's own instant by splitting the IMU interval):
antenna position z = IMU position + C_b^n r + s_p u_p + s_f u_f + white, velocity
z = v + C_b^n (w_eb^b x r) + s_v u_v + white, s the per-epoch scales (uere x DOP); an extended
(linearised) Kalman update in NED metres with Joseph's form over the rows the epoch has and uses. The body
rate in the lever arm's velocity (and in its Jacobian) is the caller's, w_epoch: the mean over
the samples around the epoch. One gyro sample would do for the value, its noise counted in R;
but the Jacobian of C_b^n (w x r) in yaw is then that noise times |r| (0.07 m/s per radian from
a 20 Hz polled sample and a 5 m mast), and every epoch of a straight drive would "observe" the
heading from it: information that is not there, which holds the yaw sigma still while the
heading drifts.

The car does not slide sideways (non-holonomic constraint): every nhc_every IMU samples the
car's lateral velocity, (C_n^b v)_y - m (C_n^b v)_x, is measured as zero with variance nhc_r (the
slip, and the lateral velocity a turn gives a point ahead of the rear axle). Without it the
heading is observed only while the car accelerates or turns (and then against the tilt, which a
20 Hz polled unit's noise lets wander); with it, whenever the car moves, to the mount's
uncertainty.

Per epoch and per group (position, velocity): an innovation gate (the group's NIS against a
chi-square bound; a run of rejections longer than gate_max is accepted, so a filter that has
lost the receiver listens again) and, optionally, the white noise's scale estimated from the
innovations (R = E[y^2] - H P H^T, exponentially averaged over adapt_epochs accepted epochs,
never below the configured noise).
"""
from __future__ import annotations

import math

import numpy as np

from labkit.core import earth
from labkit.core.jitcache import tracking_njit
from labkit.nav import kernels
from labkit.nav.kernels import FM, MP, WS_SIZE, cholesky, predict, process_noise, wrap

# Compiled code of labkit.nav.kernels (and through it the Earth model) runs inside these
# functions: their cache entries are keyed on those files too.
njit = tracking_njit(__file__, kernels.__file__, earth.__file__)
OM = kernels.OM
N_X, N_U, N_S = 15, 10, 25
I_MOUNT = N_X + 6           # the mount's yaw (rad): a constant, tau = inf
I_FAST = N_X + 7            # the receiver's fast position error (multipath), N E D
K2_MAX = 400.0            # the estimated white-noise scale stays below 20x in sigma
OK, FAIL_PREDICT, FAIL_UPDATE, FAIL_NONFINITE = 0, 1, 2, 3
CIRC = np.zeros(N_X, np.bool_)
CIRC[6:9] = True


@njit(cache=True, error_model="numpy", fastmath=FM)
def _radii(lat):
    """(R_M, R_N) of the Earth model."""
    return kernels._radii(math.sin(lat))


@njit(cache=True, error_model="numpy", fastmath=FM)
def _cnb(roll, pitch, yaw, c):
    """C_n^b = R1(roll) R2(pitch) R3(yaw) into c (3, 3)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    c[0, 0], c[0, 1], c[0, 2] = cp * cy, cp * sy, -sp
    c[1, 0], c[1, 1], c[1, 2] = sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, sr * cp
    c[2, 0], c[2, 1], c[2, 2] = cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp


@njit(cache=True, error_model="numpy", fastmath=FM)
def lever_terms(x, roll, pitch, yaw, gyro, r, out):
    """out[:3] = C_b^n r (NED m), out[3:] = C_b^n (w_eb^b x r) (m/s), w_eb = w_ib - C_n^b w_ie."""
    c = np.empty((3, 3))
    _cnb(roll, pitch, yaw, c)
    lat = x[0]
    wie = (OM * math.cos(lat), 0.0, -OM * math.sin(lat))
    w = np.empty(3)
    for i in range(3):
        w[i] = gyro[i] - x[12 + i] - (c[i, 0] * wie[0] + c[i, 1] * wie[1] + c[i, 2] * wie[2])
    wx = (w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2], w[0] * r[1] - w[1] * r[0])
    for i in range(3):
        out[i] = c[0, i] * r[0] + c[1, i] * r[1] + c[2, i] * r[2]
        out[3 + i] = c[0, i] * wx[0] + c[1, i] * wx[1] + c[2, i] * wx[2]


@njit(cache=True, error_model="numpy", fastmath=FM)
def measure(x, u, P, gyro, r, z_pos, z_vel, scale, H, y, resid):
    """Linearised measurement of one epoch: H (6, 25), innovation y (6), and the residual
    resid (6) = fix minus the filter's antenna (without the receiver-error estimate s u)."""
    lat, h = x[0], x[2]
    rm, rn = _radii(lat)
    cl = math.cos(lat)
    lt = np.empty(6)
    lever_terms(x, x[6], x[7], x[8], gyro, r, lt)
    for i in range(6):
        for j in range(N_S):
            H[i, j] = 0.0
    # antenna NED metres from the IMU's predicted position; the fix in the same frame
    resid[0] = (z_pos[0] - x[0]) * (rm + h) - lt[0]
    resid[1] = wrap(z_pos[1] - x[1]) * (rn + h) * cl - lt[1]
    resid[2] = -(z_pos[2] - x[2]) - lt[2]
    for i in range(3):
        resid[3 + i] = z_vel[i] - x[3 + i] - lt[3 + i]
        y[i] = resid[i] - scale[i] * u[i] - scale[6 + i] * u[7 + i]
        y[3 + i] = resid[3 + i] - scale[3 + i] * u[3 + i]
    H[0, 0] = rm + h
    H[1, 1] = (rn + h) * cl
    H[2, 2] = -1.0
    for i in range(3):
        H[i, 15 + i] = scale[i]
        H[i, I_FAST + i] = scale[6 + i]
        H[3 + i, 18 + i] = scale[3 + i]
        H[3 + i, 3 + i] = 1.0
    # attitude columns by central differences of the lever-arm terms
    d = 1e-6
    lp, lm = np.empty(6), np.empty(6)
    for k in range(3):
        a = [x[6], x[7], x[8]]
        a[k] += d
        lever_terms(x, a[0], a[1], a[2], gyro, r, lp)
        a[k] -= 2 * d
        lever_terms(x, a[0], a[1], a[2], gyro, r, lm)
        for i in range(6):
            H[i, 6 + k] = (lp[i] - lm[i]) / (2 * d)
    # gyro-drift columns: d/db_g of C_b^n (w x r) = C_b^n [r x]
    c = np.empty((3, 3))
    _cnb(x[6], x[7], x[8], c)
    rx = ((0.0, -r[2], r[1]), (r[2], 0.0, -r[0]), (-r[1], r[0], 0.0))
    for i in range(3):
        for k in range(3):
            s = 0.0
            for m in range(3):
                s += c[m, i] * rx[m][k]
            H[3 + i, 12 + k] = s


@njit(cache=True, error_model="numpy", fastmath=FM)
def kalman_update(x, u, P, H, y, rdiag, rows, nrow, Ls, apply):
    """Update with the selected rows of (H, y, R); returns (ok, NIS) and the innovation 1-sigma
    in rdiag's place (S_ii). With apply False only S and NIS are formed (a gated epoch)."""
    Hs = np.empty((nrow, N_S))
    ys = np.empty(nrow)
    for a in range(nrow):
        ys[a] = y[rows[a]]
        for j in range(N_S):
            Hs[a, j] = H[rows[a], j]
    PHt = np.dot(P, Hs.T)                      # (25, m)
    S = np.dot(Hs, PHt)
    for a in range(nrow):
        S[a, a] += rdiag[rows[a]]
    sdiag = np.empty(nrow)
    for a in range(nrow):
        sdiag[a] = S[a, a]
    if not cholesky(S, nrow, Ls):
        return False, 0.0, sdiag
    # K^T = S^-1 (P H^T)^T by two triangular solves; NIS = |Ls^-1 y|^2
    KT = PHt.T.copy()
    v = ys.copy()
    for i in range(nrow):
        for k in range(i):
            v[i] -= Ls[i, k] * v[k]
            for col in range(N_S):
                KT[i, col] -= Ls[i, k] * KT[k, col]
        v[i] /= Ls[i, i]
        for col in range(N_S):
            KT[i, col] /= Ls[i, i]
    nis = 0.0
    for i in range(nrow):
        nis += v[i] * v[i]
    if not apply:
        return True, nis, sdiag
    for i in range(nrow - 1, -1, -1):
        for k in range(i + 1, nrow):
            for col in range(N_S):
                KT[i, col] -= Ls[k, i] * KT[k, col]
        for col in range(N_S):
            KT[i, col] /= Ls[i, i]
    for col in range(N_S):
        dx = 0.0
        for a in range(nrow):
            dx += KT[a, col] * ys[a]
        if col < N_X:
            x[col] += dx
        else:
            u[col - N_X] += dx
    for i in range(6, 9):
        x[i] = wrap(x[i])
    # Joseph form: P = (I - K H) P (I - K H)^T + K R K^T
    IKH = -np.dot(KT.T, Hs)
    for i in range(N_S):
        IKH[i, i] += 1.0
    Pn = np.dot(np.dot(IKH, P), IKH.T)
    for i in range(N_S):
        for j in range(N_S):
            s = 0.0
            for a in range(nrow):
                s += KT[a, i] * rdiag[rows[a]] * KT[a, j]
            Pn[i, j] += s
    for i in range(N_S):
        for j in range(i + 1):
            P[i, j] = P[j, i] = 0.5 * (Pn[i, j] + Pn[j, i])
    return True, nis, sdiag


@njit(cache=True, error_model="numpy", fastmath=FM)
def _predict_all(x, u, P, kappa, g0, a0, g1, a1, dt, tau, q, Q, cmask, L, A, WS, dev, devw, wts,
               P16, mu16, Pxu, phi):
    process_noise(x, dt, N_X, q[0], q[1], q[2], q[3], Q)
    for i in range(N_X):
        for j in range(N_U):
            Pxu[i, j] = P[i, N_X + j]
    if not predict(x, P, N_X, kappa, g0, a0, g1, a1, dt, Q, cmask, L, A, WS, dev, devw, wts,
                   P16, mu16):
        return False
    # F P_xu with F = 0.5 D L^-1: forward-solve L Y = P_xu, then 0.5 D Y
    for j in range(N_U):
        for i in range(N_X):
            s = Pxu[i, j]
            for k in range(i):
                s -= L[i, k] * Pxu[k, j]
            Pxu[i, j] = s / L[i, i]
    o = 0 if kappa == 0.0 else 1
    for j in range(N_U):
        phi[j] = math.exp(-dt / tau[j]) if tau[j] > 0.0 else 0.0
    for i in range(N_X):
        for j in range(N_U):
            s = 0.0
            for k in range(N_X):
                s += (dev[o + k, i] - dev[o + N_X + k, i]) * Pxu[k, j]
            P[i, N_X + j] = P[N_X + j, i] = 0.5 * s * phi[j]
    for i in range(N_U):
        u[i] *= phi[i]
        for j in range(N_U):
            P[N_X + i, N_X + j] *= phi[i] * phi[j]
        P[N_X + i, N_X + i] += 1.0 - phi[i] * phi[i]
    return True


@njit(cache=True, error_model="numpy", fastmath=FM)
def _finite(x, u, P):
    for i in range(N_X):
        if not math.isfinite(x[i]):
            return False
    for i in range(N_S):
        if not math.isfinite(P[i, i]) or P[i, i] < 0.0:
            return False
    s = 0.0
    for i in range(N_U):
        s += u[i]
    return math.isfinite(s)


@njit(cache=True, error_model="numpy", fastmath=FM)
def _record(t, x, u, P, row, hist_t, hist_x, hist_sd, hist_ppos):
    hist_t[row] = t
    for i in range(N_X):
        hist_x[row, i] = x[i]
    for i in range(N_U):
        hist_x[row, N_X + i] = u[i]
    for i in range(N_S):
        hist_sd[row, i] = math.sqrt(max(P[i, i], 0.0))
    rm, rn = _radii(x[0])
    c = (rm + x[2], (rn + x[2]) * math.cos(x[0]), -1.0)
    m = 0
    for i in range(3):
        for j in range(i, 3):
            hist_ppos[row, m] = c[i] * c[j] * P[i, j]
            m += 1


@njit(cache=True, error_model="numpy", fastmath=FM)
def _redraw(u, P, keep):
    """The receiver's position error partly re-drawn: u_p <- keep u_p + sqrt(1 - keep^2) n."""
    for a in range(3):
        i = N_X + a
        u[a] *= keep
        for j in range(N_S):
            if j != i:
                P[i, j] *= keep
                P[j, i] *= keep
        P[i, i] = keep * keep * P[i, i] + 1.0 - keep * keep


@njit(cache=True, error_model="numpy", fastmath=FM)
def _lateral(x, u, roll, pitch, yaw):
    """The car's lateral velocity: (C_n^b v)_y - m (C_n^b v)_x, and (C_n^b v)_x."""
    c = np.empty((3, 3))
    _cnb(roll, pitch, yaw, c)
    vx = c[0, 0] * x[3] + c[0, 1] * x[4] + c[0, 2] * x[5]
    vy = c[1, 0] * x[3] + c[1, 1] * x[4] + c[1, 2] * x[5]
    return vy - u[6] * vx, vx


@njit(cache=True, error_model="numpy", fastmath=FM)
def measure_nhc(x, u, H, y):
    """Row 0 of H (1, 25) and y (1,) for the lateral-velocity constraint (z = 0)."""
    for j in range(N_S):
        H[0, j] = 0.0
    c = np.empty((3, 3))
    _cnb(x[6], x[7], x[8], c)
    h, vx = _lateral(x, u, x[6], x[7], x[8])
    y[0] = -h
    for i in range(3):
        H[0, 3 + i] = c[1, i] - u[6] * c[0, i]
    d = 1e-6
    for k in range(3):
        a = [x[6], x[7], x[8]]
        a[k] += d
        hp, _ = _lateral(x, u, a[0], a[1], a[2])
        a[k] -= 2 * d
        hm, _ = _lateral(x, u, a[0], a[1], a[2])
        H[0, 6 + k] = (hp - hm) / (2 * d)
    H[0, I_MOUNT] = -vx


@njit(cache=True, error_model="numpy", fastmath=FM)
def _group_nis(x, u, P, H, y, r, rows, n, Ls):
    """NIS of the n rows given (no update) and the rows' H P H^T (in r's place returned)."""
    ok, v, sd = kalman_update(x, u, P, H, y, r, rows, n, Ls, False)
    return ok, v, sd


@njit(cache=True, error_model="numpy", fastmath=FM)
def run_loose(t, gyro, accel, tg, z_pos, z_vel, scale, rdiag, use, has_fix, w_epoch, x0, u0, P0,
              kappa, q, tau, lever, every, gate_chi2, gate_max, adapt_epochs, nhc_every, nhc_r,
              set_change, keep):
    """The whole drive. t (N,), gyro/accel (N, 3) SI; epochs tg (M,), z_pos (M, 3) lat, lon
    (rad), h; z_vel (M, 3); scale (M, 9) per unit of u (m, m/s: slow position, velocity, fast
    position); rdiag (M, 6) configured white
    variances (m^2, (m/s)^2); use (M, 6) rows to update with; has_fix (M,); w_epoch (M, 3) the
    body rate (rad/s) the lever arm's velocity is taken with at each epoch. q = (q_accel,
    q_gyro, q_accel_bias, q_gyro_bias); tau (6,) correlation times of u (0: none).
    gate_chi2 (4,): NIS bound for 0..3 rows of a group (0: no gate); gate_max: longest run of
    rejected epochs per group before one is accepted; adapt_epochs: averaging length of the
    white-noise scale estimate (0: the configured noise as it is); nhc_every: the lateral
    constraint every this many samples (0: none), nhc_r (N,) its variance at each sample;
    set_change (M,): the receiver's satellite set changed at this epoch, and its position error
    keeps only `keep` of itself (u_p <- keep u_p + sqrt(1 - keep^2) n: the solution jumps).
    Returns (status, index, hist_t, hist_x (rows, 25), hist_sd (rows, 25), hist_ppos (rows, 6:
    NN NE ND EE ED DD, m^2), innov (M, 6), innov_var (M, 6), resid (M, 6), nis (M,),
    rejected (M, 2), k2 (M, 2) white-noise scale (variance) in force, nhc (3,: constraints
    applied, rejected, sum of their NIS), x, u, P).
    """
    N, M = t.shape[0], tg.shape[0]
    x, u, P = x0.copy(), u0.copy(), P0.copy()
    cmask = np.zeros(N_X)
    for i in range(6, 9):
        cmask[i] = 1.0
    Q, L, A = np.zeros((15, 15)), np.zeros((15, 15)), np.zeros((15, 15))
    WS = np.zeros(WS_SIZE)
    dev, devw = np.zeros((MP, 16)), np.zeros((16, MP))
    wts, P16, mu16 = np.zeros(MP), np.zeros((16, 16)), np.zeros(16)
    Pxu = np.zeros((N_X, N_U))
    phi = np.zeros(N_U)
    H, y, res, Ls = np.zeros((6, N_S)), np.zeros(6), np.zeros(6), np.zeros((6, 6))
    r = np.zeros(6)
    gi, ai = np.zeros(3), np.zeros(3)
    gc, ac = np.zeros(3), np.zeros(3)
    rows = np.zeros(6, np.int64)
    grow = np.zeros(3, np.int64)
    n_rows = (N - 1) // every + 1 + (1 if (N - 1) % every != 0 else 0)
    hist_t, hist_x = np.zeros(n_rows), np.zeros((n_rows, N_S))
    hist_sd, hist_ppos = np.zeros((n_rows, N_S)), np.zeros((n_rows, 6))
    innov = np.full((M, 6), np.nan)
    innov_var = np.full((M, 6), np.nan)
    resid = np.full((M, 6), np.nan)
    nis = np.full(M, np.nan)
    rejected = np.zeros((M, 2), np.bool_)
    k2_hist = np.ones((M, 2))
    k2 = np.ones(2)
    run = np.zeros(2, np.int64)                 # consecutive rejected epochs per group
    m_y2, m_hph, m_r, n_ad = np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)
    Hn, yn, rn_, row0 = np.zeros((1, N_S)), np.zeros(1), np.zeros(1), np.zeros(1, np.int64)
    nhc = np.zeros(3)
    nhc_run = 0
    j = 0
    while j < M and tg[j] <= t[0]:
        j += 1
    _record(t[0], x, u, P, 0, hist_t, hist_x, hist_sd, hist_ppos)
    row = 1
    for k in range(1, N):
        t_cur = t[k - 1]
        for i in range(3):
            gc[i], ac[i] = gyro[k - 1, i], accel[k - 1, i]
        while j < M and tg[j] <= t[k]:
            f = (tg[j] - t[k - 1]) / (t[k] - t[k - 1])
            for i in range(3):
                gi[i] = gyro[k - 1, i] + f * (gyro[k, i] - gyro[k - 1, i])
                ai[i] = accel[k - 1, i] + f * (accel[k, i] - accel[k - 1, i])
            if tg[j] > t_cur:
                if not _predict_all(x, u, P, kappa, gc, ac, gi, ai, tg[j] - t_cur, tau, q, Q,
                                  cmask, L, A, WS, dev, devw, wts, P16, mu16, Pxu, phi):
                    return (FAIL_PREDICT, k, hist_t, hist_x, hist_sd, hist_ppos, innov,
                            innov_var, resid, nis, rejected, k2_hist, nhc, x, u, P)
                t_cur = tg[j]
                for i in range(3):
                    gc[i], ac[i] = gi[i], ai[i]
            if set_change[j] and keep < 1.0:
                _redraw(u, P, keep)
            if has_fix[j]:
                measure(x, u, P, w_epoch[j], lever, z_pos[j], z_vel[j], scale[j], H, y, res)
                for i in range(6):
                    r[i] = rdiag[j, i] * k2[i // 3]
                n = 0
                for i in range(6):
                    if np.isfinite(y[i]):
                        rows[n] = i
                        n += 1
                if n > 0:
                    ok, v, sd = kalman_update(x, u, P, H, y, r, rows, n, Ls, False)
                    for a in range(n):
                        innov_var[j, rows[a]] = sd[a]
                for i in range(6):
                    innov[j, i], resid[j, i] = y[i], res[i]
                k2_hist[j, 0], k2_hist[j, 1] = k2[0], k2[1]
                n = 0
                for grp in range(2):
                    m = 0
                    for i in range(3 * grp, 3 * grp + 3):
                        if use[j, i] and np.isfinite(y[i]):
                            grow[m] = i
                            m += 1
                    if m == 0:
                        continue
                    ok, v, sd = _group_nis(x, u, P, H, y, r, grow, m, Ls)
                    if not ok:
                        return (FAIL_UPDATE, k, hist_t, hist_x, hist_sd, hist_ppos, innov,
                                innov_var, resid, nis, rejected, k2_hist, nhc, x, u, P)
                    if gate_chi2[m] > 0.0 and v > gate_chi2[m] and run[grp] < gate_max:
                        rejected[j, grp] = True
                        run[grp] += 1
                        continue
                    run[grp] = 0
                    if adapt_epochs > 0.0:
                        # R = E[y^2] - H P H^T over the group's rows, against the configured R
                        ys, hs, rs = 0.0, 0.0, 0.0
                        for a in range(m):
                            ys += y[grow[a]] * y[grow[a]]
                            hs += sd[a] - r[grow[a]]
                            rs += rdiag[j, grow[a]]
                        n_ad[grp] += 1.0
                        w = max(1.0 / n_ad[grp], 1.0 / adapt_epochs)
                        m_y2[grp] += w * (ys - m_y2[grp])
                        m_hph[grp] += w * (hs - m_hph[grp])
                        m_r[grp] += w * (rs - m_r[grp])
                        if n_ad[grp] >= 20.0 and m_r[grp] > 0.0:
                            k2[grp] = min(max((m_y2[grp] - m_hph[grp]) / m_r[grp], 1.0),
                                          K2_MAX)
                    for a in range(m):
                        rows[n] = grow[a]
                        n += 1
                if n > 0:
                    ok, v, sd = kalman_update(x, u, P, H, y, r, rows, n, Ls, True)
                    if not ok:
                        return (FAIL_UPDATE, k, hist_t, hist_x, hist_sd, hist_ppos, innov,
                                innov_var, resid, nis, rejected, k2_hist, nhc, x, u, P)
                    nis[j] = v
            j += 1
        if t[k] > t_cur:
            if not _predict_all(x, u, P, kappa, gc, ac, gyro[k], accel[k], t[k] - t_cur, tau, q,
                              Q, cmask, L, A, WS, dev, devw, wts, P16, mu16, Pxu, phi):
                return (FAIL_PREDICT, k, hist_t, hist_x, hist_sd, hist_ppos, innov, innov_var,
                        resid, nis, rejected, k2_hist, nhc, x, u, P)
        if nhc_every > 0 and k % nhc_every == 0:
            measure_nhc(x, u, Hn, yn)
            rn_[0] = nhc_r[k]
            ok, v, sd = kalman_update(x, u, P, Hn, yn, rn_, row0, 1, Ls, False)
            if not ok:
                return (FAIL_UPDATE, k, hist_t, hist_x, hist_sd, hist_ppos, innov, innov_var,
                        resid, nis, rejected, k2_hist, nhc, x, u, P)
            if gate_chi2[1] > 0.0 and v > gate_chi2[1] and nhc_run < gate_max:
                nhc[1] += 1.0
                nhc_run += 1
            else:
                nhc_run = 0
                ok, v, sd = kalman_update(x, u, P, Hn, yn, rn_, row0, 1, Ls, True)
                nhc[0] += 1.0
                nhc[2] += v
        if not _finite(x, u, P):
            return (FAIL_NONFINITE, k, hist_t, hist_x, hist_sd, hist_ppos, innov, innov_var,
                    resid, nis, rejected, k2_hist, nhc, x, u, P)
        if k % every == 0 or k == N - 1:
            _record(t[k], x, u, P, row, hist_t, hist_x, hist_sd, hist_ppos)
            row += 1
    return (OK, N - 1, hist_t, hist_x, hist_sd, hist_ppos, innov, innov_var, resid, nis,
            rejected, k2_hist, nhc, x, u, P)
