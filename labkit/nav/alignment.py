"""Initial state of the field navigator: levelling, static gyro bias, heading from GPS, priors.

- Roll and pitch: accelerometer levelling over the static period, solved jointly with the
  accelerometer bias as a linear-Gaussian problem (mean specific force = C_n^b (0, 0, -g) + b_a):
  a horizontal bias and a tilt are indistinguishable at rest, so the prior comes out with their
  correlation (roll error = b_y error / g, pitch error = -b_x error / g) instead of two
  independent sigmas; the vertical bias is refined by |f| against g.
- Gyro drifts: mean rate over the static period minus the Earth rate in the body, fused with the
  prior (calibration or data sheet) by inverse variances.
- Heading: the course of the displacement from the parked position (the thesis's P1) to the
  farthest fix of the first straight stretch (P2), ended where the GPS course departs from it.
- Priors: a calibration result (`labkit calibrate --json`) with its sigma widened by the unit's
  turn-on repeatability, or zero with the data-sheet bounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.core.angles import wrap_rad
from labkit.core.errors import LabkitError
from labkit.core import earth
from labkit.core.earth import lever_arm_offset


@dataclass
class InitialState:
    t_s: float                       # time of the IMU sample the filter starts at
    index: int                       # that sample's index
    x: np.ndarray                    # (15,) SI
    P: np.ndarray                    # (25, 25): 15 navigation states, receiver errors, mount yaw
    heading: dict = field(default_factory=dict)
    attitude_source: str = ""
    bias_source: str = ""
    static_period_s: tuple | None = None
    static_source: str = ""                       # what decided the static period
    notes: list = field(default_factory=list)


def _ar1_sigma_of_mean(x: np.ndarray) -> np.ndarray:
    """1-sigma of the sample mean per column, widened for lag-one correlation (AR(1))."""
    n = x.shape[0]
    d = x - x.mean(0)
    var = (d * d).mean(0)
    rho = np.clip((d[1:] * d[:-1]).mean(0) / np.maximum(var, 1e-300), -0.5, 0.95)
    return np.sqrt(var / n * (1 + rho) / (1 - rho))


def level(accel_mean, b_a0, sigma_ba, sigma_mean, g_mps2):
    """(roll, pitch, b_a, P (5, 5) over roll, pitch, b_a) from the mean specific force."""
    f = np.asarray(accel_mean, float) - b_a0
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
    # f(roll, pitch) = -g (-sin p, sin r cos p, cos r cos p) and its Jacobian
    f_model = -g_mps2 * np.array([-sp, sr * cp, cr * cp])
    j = -g_mps2 * np.array([[0.0, -cp], [cr * cp, -sr * sp], [-sr * cp, -cr * sp]])
    H = np.hstack([j, np.eye(3)])
    p_prior = np.diag([0.5**2, 0.5**2, *np.square(sigma_ba)])
    r_inv = np.diag(1.0 / np.square(sigma_mean))
    P = np.linalg.inv(np.linalg.inv(p_prior) + H.T @ r_inv @ H)
    ds = P @ H.T @ r_inv @ (np.asarray(accel_mean, float) - f_model - b_a0)
    return roll + ds[0], pitch + ds[1], b_a0 + ds[2:], 0.5 * (P + P.T)


def heading_from_gps(data, t1_s, pdop_max, uere_m, straight_tol_deg=5.0, max_baseline_m=600.0,
                     dops=None):
    """Course P1 -> P2 (rad) and its 1-sigma from the GPS fixes; None if no straight departure.
    dops: (HDOP, PDOP) per epoch as the navigator models them (default: as reported)."""
    g = data.gps
    hdop, pdop = (g.hdop, g.pdop) if dops is None else dops
    ok = g.has_fix & (np.nan_to_num(pdop, nan=np.inf) <= pdop_max)
    parked = np.flatnonzero(ok & (g.t_s <= t1_s))
    after = np.flatnonzero(ok & (g.t_s > t1_s))
    if parked.size == 0 or after.size == 0:
        return None
    lat0 = math.radians(float(np.mean(g.lat_deg[parked])))
    rm, rn = earth.radii_m(lat0)
    h0 = float(np.mean(g.h_m[parked]))
    p1 = np.array([np.mean(g.lat_deg[parked]), np.mean(g.lon_deg[parked])])
    dn = np.radians(g.lat_deg[after] - p1[0]) * (rm + h0)
    de = np.radians(g.lon_deg[after] - p1[1]) * (rn + h0) * math.cos(lat0)
    dist = np.hypot(dn, de)
    speed = np.hypot(g.vel_ned_mps[after, 0], g.vel_ned_mps[after, 1])
    cog = np.arctan2(g.vel_ned_mps[after, 1], g.vel_ned_mps[after, 0])
    far = dist >= 20.0
    if not far.any():
        return None
    start = int(np.flatnonzero(far)[0])
    # the straight ends where the GPS course (from Doppler velocity: a fraction of a degree)
    # leaves the course of the first moving fixes
    moving = np.flatnonzero(speed > 2.0)
    if moving.size == 0:
        return None
    ref = float(np.median(cog[moving[:5]]))
    last = start
    for i in range(start, after.size):
        if dist[i] > max_baseline_m:
            break
        if speed[i] > 2.0 and abs(wrap_rad(cog[i] - ref)) > math.radians(straight_tol_deg):
            break
        last = i
    base = float(dist[last])
    yaw = math.atan2(de[last], dn[last])
    # two positions each with horizontal error ~ uere HDOP / sqrt2 per axis, across the baseline
    hd = float(np.nanmedian(hdop[after[:last + 1]]))
    sigma = math.sqrt(2.0) * uere_m * hd / math.sqrt(2.0) / base
    return {"yaw_rad": yaw, "sigma_rad": sigma, "baseline_m": base,
            "p2_t_s": float(g.t_s[after[last]]), "n_parked_fixes": int(parked.size)}


def bias_priors(options):
    """(b_a m/s^2, sigma, b_g rad/s, sigma, source) from a calibration dict or the data sheet."""
    cal = options.calibration
    if cal is None:
        return (np.zeros(3), np.full(3, options.accel_bias_sigma0_mps2), np.zeros(3),
                np.full(3, math.radians(options.gyro_drift_sigma0_dps)), "data sheet")
    try:
        ba = np.asarray(cal["accel_bias"]["value"], float)
        sa = np.asarray(cal["accel_bias"]["sigma"], float)
        bg = np.asarray(cal["gyro_drift"]["value"], float)
        sg = np.asarray(cal["gyro_drift"]["sigma"], float)
    except (KeyError, TypeError, ValueError) as e:
        raise LabkitError(f"calibration: expected accel_bias.value/sigma and "
                          f"gyro_drift.value/sigma (labkit calibrate --json), got: {e}") from None
    if not all(a.shape == (3,) and np.isfinite(a).all() for a in (ba, sa, bg, sg)):
        raise LabkitError("calibration: each of accel_bias/gyro_drift value/sigma needs 3 numbers")
    sa = np.hypot(sa, options.repeatability_accel_mps2)
    sg = np.hypot(sg, options.repeatability_gyro_dps)
    return ba, sa, np.radians(bg), np.radians(sg), "calibration"


def initial_state(data, options, noise_psd) -> InitialState:
    """The filter's start: at the end of the static period, or at the first fix if none."""
    imu, gps = data.imu, data.gps
    from labkit.nav.gps_input import model_dops
    from labkit.nav.static import find_static_period, static_from_given

    ba0, sba, bg0, sbg, bias_source = bias_priors(options)
    period = (static_from_given(*options.static_period_s) if options.static_period_s
              else find_static_period(data, options))
    static = period.as_tuple() if period is not None else None
    notes = list(period.notes) if period is not None else []
    site_lat = data.site.lat_rad
    heading = None
    if static is not None:
        t1 = static[1]
        hd_m, _, pd_m, _ = model_dops(gps, options)
        heading = heading_from_gps(data, t1, options.pdop_max, options.gps_uere_m,
                                   dops=(hd_m, pd_m))
    if options.initial_attitude_deg is not None:
        att = np.radians(np.asarray(options.initial_attitude_deg, float))
        att_sd = np.radians(np.asarray(options.initial_attitude_sigma_deg, float))
        attitude_source = "given"
    elif static is None:
        raise LabkitError("navigate: no static period at the start to level the IMU and no "
                          "initial attitude given (--initial-attitude roll,pitch,yaw)")
    elif heading is None:
        raise LabkitError("navigate: no straight GPS departure after the static period to take "
                          "the heading from; give --initial-attitude roll,pitch,yaw")
    else:
        attitude_source = "levelling + GPS course"
    if static is not None:
        sel = (imu.t_s >= static[0]) & (imu.t_s <= static[1])
        if sel.sum() < 20:
            raise LabkitError(f"navigate: static period {static[0]:.1f}-{static[1]:.1f} s "
                              f"holds only {int(sel.sum())} IMU samples")
        start = int(np.flatnonzero(sel)[-1])
        f_mean = imu.accel_mps2[sel].mean(0)
        f_sd = _ar1_sigma_of_mean(imu.accel_mps2[sel])
        g = float(earth.gravity_mps2(site_lat, data.site.height_m))
        roll, pitch, ba, P5 = level(f_mean, ba0, sba, np.maximum(f_sd, 1e-5), g)
        if attitude_source == "given":
            roll, pitch = att[0], att[1]
        yaw = att[2] if attitude_source == "given" else heading["yaw_rad"]
        yaw_sd = (att_sd[2] if attitude_source == "given"
                  else math.hypot(heading["sigma_rad"], math.radians(options.heading_mount_sigma_deg)))
        # gyro drift: static mean minus the Earth rate seen in the body
        c_nb = earth.dcm_ned_to_body(roll, pitch, yaw)
        w_mean = np.radians(imu.rate_dps[sel].mean(0))
        w_sd = np.radians(_ar1_sigma_of_mean(imu.rate_dps[sel]))
        b_meas = w_mean - c_nb @ earth.earth_rate_ned_rps(site_lat)
        var_meas = w_sd**2 + (earth.OMEGA_IE_RPS * math.cos(site_lat) * yaw_sd) ** 2
        var_bg = 1.0 / (1.0 / sbg**2 + 1.0 / var_meas)
        bg = var_bg * (bg0 / sbg**2 + b_meas / var_meas)
        fix = np.flatnonzero(gps.has_fix & (gps.t_s <= imu.t_s[start]))
        if fix.size == 0:
            raise LabkitError("navigate: no GPS fix during the static period")
        vel0, vel_sd = np.zeros(3), np.full(3, 0.02)
    else:
        _, _, pd_m, _ = model_dops(gps, options)
        fix = np.flatnonzero(gps.has_fix & (np.nan_to_num(pd_m, nan=np.inf) <= options.pdop_max))
        if fix.size == 0:
            raise LabkitError("navigate: no usable GPS fix to start from")
        start = int(np.searchsorted(imu.t_s, gps.t_s[fix[0]]))
        if start >= imu.t_s.size - 10:
            raise LabkitError("navigate: the first usable GPS fix comes after the IMU record")
        roll, pitch, yaw = att
        ba, bg, var_bg = ba0, bg0, sbg**2
        P5 = np.diag([att_sd[0]**2, att_sd[1]**2, *sba**2])
        yaw_sd = att_sd[2]
        fix = fix[:1]
        vel0, vel_sd = np.nan_to_num(np.asarray(gps.vel_ned_mps[fix[-1]], float)), np.full(3, 0.1)
        notes.append("no static period: started moving from the first fix, attitude given")
    if attitude_source == "given" and static is not None:
        # levelling not used for roll/pitch: the given sigma, bias uncorrelated with them
        P5 = np.diag([att_sd[0]**2, att_sd[1]**2, *np.diag(P5)[2:]])
    j = fix[-1]
    c_nb = earth.dcm_ned_to_body(roll, pitch, yaw)
    lat_a, lon_a = math.radians(gps.lat_deg[j]), math.radians(gps.lon_deg[j])
    dlat, dlon, dh = lever_arm_offset(c_nb, lat_a, gps.h_m[j], data.lever_arm_m)
    x = np.zeros(15)
    x[0:3] = lat_a - dlat, lon_a - dlon, gps.h_m[j] - dh
    x[3:6] = vel0
    x[6:9] = roll, pitch, yaw
    x[9:12], x[12:15] = ba, bg
    P = np.zeros((25, 25))
    rm, rn = earth.radii_m(x[0])
    to_state = np.array([1.0 / (rm + x[2]), 1.0 / ((rn + x[2]) * math.cos(x[0])), -1.0])
    hdop, vdop, _, _ = model_dops(gps, options)
    hd, vd = hdop[j], vdop[j]
    dop = np.array([hd / math.sqrt(2), hd / math.sqrt(2), vd])
    s, f, w = (options.gps_uere_m * dop, options.gps_fast_m * dop, options.gps_white_m * dop)
    lever_sd = np.linalg.norm(data.lever_arm_m) * math.radians(1.0)   # attitude error x lever
    # position error = s u + f u_f + white (+ lever arm x attitude error) while the estimates of
    # u and u_f are 0: their errors are -u, -u_f, so each is anti-correlated with it by s, f
    for i in range(3):
        P[i, i] = (s[i]**2 + f[i]**2 + w[i]**2 + lever_sd**2) * to_state[i]**2
        P[i, 15 + i] = P[15 + i, i] = -s[i] * to_state[i]
        P[i, 22 + i] = P[22 + i, i] = -f[i] * to_state[i]
        P[15 + i, 15 + i] = 1.0
        P[22 + i, 22 + i] = 1.0
        P[18 + i, 18 + i] = 1.0                      # the velocity error: stationary, unit
        P[3 + i, 3 + i] = vel_sd[i]**2
    idx = [6, 7, 9, 10, 11]
    P[np.ix_(idx, idx)] = P5
    P[8, 8] = yaw_sd**2
    # the mount's yaw m: the IMU yaw is the car's course + m, so a heading taken from the GPS
    # course carries -m in its error (covariance +sigma_m^2 between the two errors)
    sm = math.radians(options.heading_mount_sigma_deg)
    P[21, 21] = max(sm, 1e-6) ** 2
    if attitude_source != "given":
        P[8, 21] = P[21, 8] = sm**2
    P[12:15, 12:15] = np.diag(var_bg)
    return InitialState(float(imu.t_s[start]), start, x, P, heading or {}, attitude_source,
                        bias_source, static, period.source if period is not None else "", notes)
