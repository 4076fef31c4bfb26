"""WGS-84 Earth model: gravity, radii and Earth rate, the one definition the simulators and every
filter use.

Angles in radians, lengths in metres, everything vectorised over numpy arrays.
"""
from __future__ import annotations

import numpy as np

A_M = 6378137.0                      # WGS-84 semi-major axis
F = 1.0 / 298.257223563              # WGS-84 flattening
B_M = A_M * (1.0 - F)                # semi-minor axis
E2 = F * (2.0 - F)                   # first eccentricity squared
OMEGA_IE_RPS = 7.2921115e-5          # Earth rotation rate (value used by the thesis)
G0_MPS2 = 9.780327                   # normal gravity at the equator


# The two formulas below are written in plain arithmetic on sin(latitude) so that the compiled
# kernels (labkit.nav.kernels) compile these very functions instead of carrying copies.

def gravity_from_sin2_mps2(sin2_lat, h_m):
    """Normal gravity magnitude from sin^2(phi), thesis appendix B (Farrell & Barth form), with
    sin^2(2 phi) = 4 sin^2(phi) (1 - sin^2(phi))."""
    s2 = sin2_lat
    g_lat = G0_MPS2 * (1.0 + 0.0053024 * s2 - 0.0000058 * 4.0 * s2 * (1.0 - s2))
    return g_lat - (3.0877e-6 - 0.0044e-6 * s2) * h_m + 0.072e-12 * h_m * h_m


def radii_from_sin_m(sin_lat):
    """(R_M meridian, R_N prime vertical) radii of curvature from sin(phi)."""
    w2 = 1.0 - E2 * sin_lat * sin_lat
    sw = np.sqrt(w2)
    return A_M * (1.0 - E2) / (w2 * sw), A_M / sw


def gravity_mps2(lat_rad, h_m):
    """Normal gravity magnitude, thesis appendix B (Farrell & Barth form)."""
    return gravity_from_sin2_mps2(np.sin(lat_rad) ** 2, h_m)


def radii_m(lat_rad):
    """(R_M meridian, R_N prime vertical) radii of curvature."""
    return radii_from_sin_m(np.sin(lat_rad))


def earth_rate_ned_rps(lat_rad):
    """w_ie^n = Omega [cos phi, 0, -sin phi], shape (..., 3)."""
    lat = np.asarray(lat_rad, dtype=float)
    return OMEGA_IE_RPS * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], axis=-1)


def dcm_ned_to_body(roll_rad, pitch_rad, yaw_rad):
    """C_n^b = R1(roll) R2(pitch) R3(yaw), shape (..., 3, 3)."""
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    sy, cy = np.sin(yaw_rad), np.cos(yaw_rad)
    c = np.empty(np.broadcast(sr, sp, sy).shape + (3, 3))
    c[..., 0, 0] = cp * cy
    c[..., 0, 1] = cp * sy
    c[..., 0, 2] = -sp
    c[..., 1, 0] = sr * sp * cy - cr * sy
    c[..., 1, 1] = sr * sp * sy + cr * cy
    c[..., 1, 2] = sr * cp
    c[..., 2, 0] = cr * sp * cy + sr * sy
    c[..., 2, 1] = cr * sp * sy - sr * cy
    c[..., 2, 2] = cr * cp
    return c


def transport_rate_ned_rps(lat_rad, h_m, v_ned_mps):
    """w_en^n = [V_E/(R_N+h), -V_N/(R_M+h), -V_E tan(phi)/(R_N+h)]."""
    r_m, r_n = radii_m(lat_rad)
    vn, ve = v_ned_mps[..., 0], v_ned_mps[..., 1]
    return np.stack([ve / (r_n + h_m), -vn / (r_m + h_m),
                     -ve * np.tan(lat_rad) / (r_n + h_m)], axis=-1)


def euler_rate_matrix(roll_rad, pitch_rad):
    """E with [roll', pitch', yaw'] = E w_nb^b for the 3-2-1 (yaw, pitch, roll) sequence."""
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    tp, cp = np.tan(pitch_rad), np.cos(pitch_rad)
    e = np.zeros(np.broadcast(sr, tp).shape + (3, 3))
    e[..., 0, 0] = 1.0
    e[..., 0, 1] = sr * tp
    e[..., 0, 2] = cr * tp
    e[..., 1, 1] = cr
    e[..., 1, 2] = -sr
    e[..., 2, 1] = sr / cp
    e[..., 2, 2] = cr / cp
    return e


def lever_arm_offset(c_nb, lat_rad, h_m, lever_arm_m):
    """(dlat, dlon, dh) of the point r (body axes) from the IMU: C_b^n r mapped to geodetic."""
    r_n = np.einsum("...ji,j->...i", c_nb, np.asarray(lever_arm_m, float))
    rm, rn = radii_m(lat_rad)
    return r_n[..., 0] / (rm + h_m), r_n[..., 1] / ((rn + h_m) * np.cos(lat_rad)), -r_n[..., 2]
