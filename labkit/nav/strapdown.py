"""NED strapdown mechanization over arrays of states, and its fixed-step RK4.

State layout (SI): lat, lon, h, V_N, V_E, V_D, roll, pitch, yaw, b_a (3), b_g (3). Every function
takes states of shape (..., 15) so that all sigma points of a filter step go through in one call.
This is the readable reference; labkit.nav.kernels carries the same equations compiled.

Input hold over one RK4 step (t0 -> t0 + dt): IMU samples are point samples, so the rate and
specific force are interpolated linearly between the sample at t0 and the sample at t0 + dt
(first-order hold). A zero-order hold would lag the body attitude by dt/2 and, on a tumbling
table, turn gravity into a spurious horizontal force of g * rate * dt / 2.
"""
from __future__ import annotations

import numpy as np

from labkit.core.angles import wrap_rad
from labkit.core import earth
from labkit.core.earth import euler_rate_matrix, transport_rate_ned_rps  # noqa: F401

LAT, LON, H, VN, VE, VD, ROLL, PITCH, YAW = range(9)
N_NAV = 9
N_FULL = 15
STATE_NAMES = ("lat", "lon", "h", "v_n", "v_e", "v_d", "roll", "pitch", "yaw",
               "b_ax", "b_ay", "b_az", "b_gx", "b_gy", "b_gz")




def nav_derivative(x, gyro_rps, accel_mps2):
    """dx/dt of the 15-state model for measured body rate and specific force; biases constant.

    x: (..., 15); gyro_rps, accel_mps2: (3,) or broadcastable to (..., 3).
    """
    x = np.asarray(x, dtype=float)
    lat, h = x[..., LAT], x[..., H]
    v = x[..., VN:VD + 1]
    vn, ve, vd = v[..., 0], v[..., 1], v[..., 2]
    roll, pitch, yaw = x[..., ROLL], x[..., PITCH], x[..., YAW]
    r_m, r_n = earth.radii_m(lat)
    sl, cl, tl = np.sin(lat), np.cos(lat), np.tan(lat)
    c_nb = earth.dcm_ned_to_body(roll, pitch, yaw)
    # f^n = C_b^n (f_meas - b_a)
    f_n = np.einsum("...ji,...j->...i", c_nb, np.asarray(accel_mps2) - x[..., 9:12])
    om = earth.OMEGA_IE_RPS
    dx = np.zeros_like(x)
    dx[..., LAT] = vn / (r_m + h)
    dx[..., LON] = ve / ((r_n + h) * cl)
    dx[..., H] = -vd
    dx[..., VN] = f_n[..., 0] - 2 * om * ve * sl + vn * vd / (r_m + h) - ve**2 * tl / (r_n + h)
    dx[..., VE] = (f_n[..., 1] + 2 * om * (vn * sl + vd * cl) + ve * vd / (r_n + h)
                   + vn * ve * tl / (r_n + h))
    dx[..., VD] = (f_n[..., 2] - 2 * om * ve * cl - ve**2 / (r_n + h) - vn**2 / (r_m + h)
                   + earth.gravity_mps2(lat, h))
    # w_nb^b = (w_meas - b_g) - C_n^b (w_ie^n + w_en^n)
    w_in = earth.earth_rate_ned_rps(lat) + transport_rate_ned_rps(lat, h, v)
    w_nb = np.asarray(gyro_rps) - x[..., 12:15] - np.einsum("...ij,...j->...i", c_nb, w_in)
    dx[..., ROLL:YAW + 1] = np.einsum("...ij,...j->...i", euler_rate_matrix(roll, pitch), w_nb)
    return dx


def rk4_step(x, gyro0_rps, accel0_mps2, gyro1_rps, accel1_mps2, dt_s):
    """One classical RK4 step of dt_s, inputs interpolated linearly from sample 0 to sample 1."""
    g0, a0 = np.asarray(gyro0_rps, float), np.asarray(accel0_mps2, float)
    g1, a1 = np.asarray(gyro1_rps, float), np.asarray(accel1_mps2, float)
    gm, am = 0.5 * (g0 + g1), 0.5 * (a0 + a1)
    k1 = nav_derivative(x, g0, a0)
    k2 = nav_derivative(x + 0.5 * dt_s * k1, gm, am)
    k3 = nav_derivative(x + 0.5 * dt_s * k2, gm, am)
    k4 = nav_derivative(x + dt_s * k3, g1, a1)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate(x0, t_s, gyro_rps, accel_mps2):
    """Free integration from x0 at t_s[0] through every sample; returns states (N, 15).

    Slow reference (one numpy call chain per step); labkit.nav.kernels.integrate is the fast path.
    """
    t = np.asarray(t_s, float)
    out = np.empty((t.size, N_FULL))
    out[0] = x0
    for k in range(1, t.size):
        out[k] = rk4_step(out[k - 1], gyro_rps[k - 1], accel_mps2[k - 1],
                          gyro_rps[k], accel_mps2[k], t[k] - t[k - 1])
    return out


def nav_errors(x, ref):
    """Navigation error of x against a reference 9-vector: metres N/E/down, m/s, radians.

    Returns (north_m, east_m, down_m, dv_n, dv_e, dv_d, droll, dpitch, dyaw) with angles wrapped.
    """
    x = np.asarray(x, float)
    ref = np.asarray(ref, float)
    r_m, r_n = earth.radii_m(ref[..., LAT])
    h = ref[..., H]
    north = (x[..., LAT] - ref[..., LAT]) * (r_m + h)
    east = wrap_rad(x[..., LON] - ref[..., LON]) * (r_n + h) * np.cos(ref[..., LAT])
    down = -(x[..., H] - ref[..., H])
    dv = x[..., VN:VD + 1] - ref[..., VN:VD + 1]
    datt = wrap_rad(x[..., ROLL:YAW + 1] - ref[..., ROLL:YAW + 1])
    return np.concatenate([np.stack([north, east, down], -1), dv, datt], axis=-1)
