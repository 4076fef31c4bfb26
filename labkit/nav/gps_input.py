"""The receiver's epochs in the navigator's units and model: DOPs where the log has none,
per-row scales and white variances (uere x DOP, or a GST sentence's sigmas), the PDOP gate and
the rows each epoch can update (a missing height or vertical velocity is a row not used)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass
class GpsInputs:
    """The fixes in the filter's units."""

    z_pos: np.ndarray        # (M, 3) lat, lon (rad), h (m); NaN: that component is missing
    z_vel: np.ndarray        # (M, 3) m/s; NaN: missing (no vertical velocity in RMC/VTG)
    scale: np.ndarray        # (M, 9) m (m/s) per unit of the receiver-error states: slow
    #                          position, velocity, fast position
    rdiag: np.ndarray        # (M, 6) white variances
    use: np.ndarray          # (M, 6) rows to update with (gates applied)
    use_pos: np.ndarray      # (M,) position used (PDOP gate)
    use_vel: np.ndarray      # (M,)
    fix: np.ndarray          # (M,)
    hdop: np.ndarray         # (M,) as used (the model's where the epoch had none)
    vdop: np.ndarray
    pdop: np.ndarray
    dop_source: np.ndarray   # (M,) 0 reported, 1 VDOP/PDOP from HDOP, 2 none: dop_default
    w_epoch: np.ndarray      # (M, 3) body rate (rad/s) for the lever arm: mean around the epoch
    set_change: np.ndarray   # (M,) the satellites used changed since the fix before


def model_dops(g, options):
    """(HDOP, VDOP, PDOP, source) per epoch: reported, or the model's where missing."""
    hd = np.asarray(g.hdop, float).copy()
    vd = np.asarray(g.vdop, float).copy()
    pd = np.asarray(g.pdop, float).copy()
    src = np.zeros(hd.size, np.int8)
    # HDOP missing but PDOP and VDOP given (rare): from the two
    both = ~np.isfinite(hd) & np.isfinite(pd) & np.isfinite(vd) & (pd > vd)
    hd[both] = np.sqrt(pd[both] ** 2 - vd[both] ** 2)
    none = ~np.isfinite(hd)
    hd[none] = options.dop_default
    src[none] = 2
    no_v = ~np.isfinite(vd)
    vd[no_v] = np.where(np.isfinite(pd[no_v]) & (pd[no_v] > hd[no_v]),
                        np.sqrt(np.maximum(pd[no_v] ** 2 - hd[no_v] ** 2, 0.0)),
                        options.vdop_per_hdop * hd[no_v])
    no_p = ~np.isfinite(pd)
    pd[no_p] = np.hypot(hd[no_p], vd[no_p])
    src[(no_v | no_p) & (src == 0)] = 1
    return hd, vd, pd, src


def gps_arrays(data, options) -> GpsInputs:
    """Fixes in the filter's units: positions (rad, rad, m), scales, variances and gates."""
    g = data.gps
    fix = np.asarray(g.has_fix, bool)
    hdop, vdop, pdop, src = model_dops(g, options)
    hd = np.where(fix, hdop, 1.0)
    vd = np.where(fix, vdop, 1.0)
    dop = np.stack([hd / math.sqrt(2), hd / math.sqrt(2), vd], -1)
    z_pos = np.where(fix[:, None], np.column_stack([np.radians(g.lat_deg), np.radians(g.lon_deg),
                                                    g.h_m]), 0.0)
    z_vel = np.where(fix[:, None], g.vel_ned_mps, 0.0)
    uere = np.broadcast_to(options.gps_uere_m * dop, dop.shape).copy()
    fast = np.broadcast_to(options.gps_fast_m * dop, dop.shape).copy()
    white = np.broadcast_to(options.gps_white_m * dop, dop.shape)
    sig = getattr(g, "sigma_ned_m", None)
    if sig is not None:
        # GST: the receiver's own 1-sigma per axis replaces uere x DOP, in the model's shares
        total = math.sqrt(options.gps_uere_m**2 + options.gps_fast_m**2
                          + options.gps_white_m**2) or 1.0
        have = fix[:, None] & np.isfinite(sig) & (np.asarray(sig) > 0)
        uere = np.where(have, sig * options.gps_uere_m / total, uere)
        fast = np.where(have, sig * options.gps_fast_m / total, fast)
        white = np.where(have, sig * options.gps_white_m / total, white)
    vscale = options.gps_velocity_correlated_mps * dop
    rdiag = np.column_stack([white ** 2, (options.gps_velocity_uere_mps * dop) ** 2])
    # the predicted antenna velocity uses the mean of n gyro samples around the epoch: their
    # white noise times the lever arm (isotropic share, 2/3 |r|^2 per axis) is measurement noise
    q, _ = options.noise_psd(data)
    w_epoch, n_mean = epoch_rates(data.imu, g.t_s)
    sigma_gyro2 = q[1] * data.imu.nominal_rate_hz / n_mean
    rdiag[:, 3:] += (sigma_gyro2 * (2.0 / 3.0)
                     * float(np.dot(data.lever_arm_m, data.lever_arm_m)))[:, None]
    rdiag = np.maximum(rdiag, 1e-8)
    good = fix & (np.where(np.isfinite(pdop), pdop, np.inf) <= options.pdop_max)
    use_vel = good if options.gate_velocity else fix
    use = np.column_stack([np.repeat(good[:, None], 3, 1), np.repeat(use_vel[:, None], 3, 1)])
    use &= np.isfinite(np.column_stack([z_pos, z_vel]))
    return GpsInputs(np.ascontiguousarray(z_pos), np.ascontiguousarray(z_vel),
                     np.ascontiguousarray(np.column_stack([uere, vscale, fast])),
                     np.ascontiguousarray(rdiag), np.ascontiguousarray(use), good, use_vel, fix,
                     hdop, vdop, pdop, src, w_epoch,
                     satellite_changes(g.n_sats, g.hdop, g.pdop, fix))


DOP_STEP = 0.15     # a DOP that moves more than this between two fixes: another geometry


def satellite_changes(n_sats, hdop, pdop, fix):
    """Epochs whose fix uses another set of satellites than the fix before: another count, or
    a reported DOP that jumps (satellites move too slowly to change a DOP by DOP_STEP in one
    epoch; one set for another of the same count does). Unknown values never count."""
    n = np.asarray(n_sats, int)
    out = np.zeros(n.size, bool)
    i = np.flatnonzero(np.asarray(fix, bool))
    if i.size < 2:
        return out
    a, b = i[:-1], i[1:]
    count = (n[a] >= 4) & (n[b] >= 4) & (n[a] != n[b])
    jump = np.zeros(b.size, bool)
    for d in (np.asarray(hdop, float), np.asarray(pdop, float)):
        with np.errstate(invalid="ignore"):
            jump |= np.abs(d[b] - d[a]) > DOP_STEP + 1e-9
    out[b] = count | jump
    return out


def epoch_rates(imu, t_epochs, half_width_s: float = 0.25):
    """(mean body rate rad/s (M, 3), samples averaged (M,)) over the IMU samples within
    half_width_s of each epoch (at least the nearest one): the lever arm's rate."""
    t = np.asarray(imu.t_s, float)
    w = np.radians(np.asarray(imu.rate_dps, float))
    te = np.asarray(t_epochs, float)
    c = np.vstack([np.zeros((1, 3)), np.cumsum(w, 0)])
    a = np.searchsorted(t, te - half_width_s, side="left")
    b = np.searchsorted(t, te + half_width_s, side="right")
    near = np.clip(np.searchsorted(t, te), 0, t.size - 1)
    empty = b <= a
    a, b = np.where(empty, near, a), np.where(empty, near + 1, b)
    n = (b - a).astype(float)
    return np.ascontiguousarray((c[b] - c[a]) / n[:, None]), n


def gate_bounds(options) -> np.ndarray:
    """NIS bound for a group of 0..3 rows (0: no gate)."""
    p = options.innovation_gate
    return np.array([0.0] + [float(chi2.ppf(p, m)) if p > 0 else 0.0 for m in (1, 2, 3)])
