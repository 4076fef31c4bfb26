"""The parked period at the start of a drive, from the IMU's own samples, the GPS speed a check.

A parked car's IMU reads a constant specific force and rate plus white noise. Over windows of
WINDOW_S the detector compares each window's mean with the mean of the still record so far,
in units of the mean's standard error (the noise measured on the still record itself, so a unit
quieter or noisier than its data sheet is judged by its own level), and each window's variance
with the still record's: the car has moved once either leaves its band (a speed change of
~0.1 m/s^2 or a turn of ~0.5 deg/s is seen within a window or two; so is the engine's vibration
rising). The period ends MARGIN_S before the first window that moved. The GPS speed checks it:
two consecutive fixes above GPS_MOVING_MPS inside the period end it there (one fix of a few
decimetres per second is receiver noise, not motion).

`find_static_period(data, options)` -> StaticPeriod, with what decided it; the navigator prints
it, and a period shorter than options.static_min_s is used with a warning.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

WINDOW_S = 2.0
MARGIN_S = 1.0
REFERENCE_S = 5.0             # the first seconds are taken as still to start the reference
MEAN_LIMIT = 4.5              # window mean off the still mean by this many standard errors
VAR_LIMIT = 2.5               # window variance over the still record's by this factor
GPS_MOVING_MPS = 0.5
MIN_USABLE_S = 5.0            # shorter: no levelling at all


@dataclass
class StaticPeriod:
    t0_s: float
    t1_s: float
    source: str                            # what ended it
    notes: list = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s

    def as_tuple(self) -> tuple:
        return (self.t0_s, self.t1_s)


def imu_still_until(t, rate_dps, accel_mps2) -> tuple[float, str]:
    """(time the IMU first moved, why); the record's end if it never did."""
    w = np.floor((t - t[0]) / WINDOW_S).astype(int)     # window of each sample
    n_w = int(w[-1]) + 1
    x = np.column_stack([rate_dps, accel_mps2])
    cnt = np.bincount(w, minlength=n_w).astype(float)
    s1 = np.stack([np.bincount(w, x[:, i], n_w) for i in range(6)], 1)
    s2 = np.stack([np.bincount(w, x[:, i] ** 2, n_w) for i in range(6)], 1)
    ok = cnt >= 4
    mean = s1 / np.maximum(cnt, 1)[:, None]
    var = np.maximum(s2 / np.maximum(cnt, 1)[:, None] - mean**2, 0.0) * (
        cnt / np.maximum(cnt - 1, 1))[:, None]
    n_ref = max(1, int(round(REFERENCE_S / WINDOW_S)))
    # the still record so far: sums over the windows accepted
    a1, a2, an = s1[:n_ref].sum(0), s2[:n_ref].sum(0), cnt[:n_ref].sum()
    for k in range(n_ref, n_w):
        if not ok[k]:
            continue
        m_ref = a1 / an
        v_ref = np.maximum(a2 / an - m_ref**2, 1e-12)
        se = np.sqrt(v_ref / cnt[k] + v_ref / an)
        z = np.abs(mean[k] - m_ref) / se
        if z.max() > MEAN_LIMIT:
            i = int(np.argmax(z))
            what = ("xyz"[i % 3] + (" gyro" if i < 3 else " accelerometer"))
            return float(t[0] + k * WINDOW_S), f"the {what} mean moved ({z.max():.1f} sigma)"
        ratio = var[k] / v_ref
        if ratio.max() > VAR_LIMIT:
            i = int(np.argmax(ratio))
            what = ("xyz"[i % 3] + (" gyro" if i < 3 else " accelerometer"))
            return float(t[0] + k * WINDOW_S), f"the {what} variance rose x{ratio.max():.1f}"
        a1, a2, an = a1 + s1[k], a2 + s2[k], an + cnt[k]
    return float(t[-1]), "still to the record's end"


def gps_moving_from(gps, t0_s: float, t1_s: float) -> float | None:
    """First of two consecutive fixes faster than GPS_MOVING_MPS within (t0, t1], or None."""
    v = np.hypot(gps.vel_ned_mps[:, 0], gps.vel_ned_mps[:, 1])
    fast = np.asarray(gps.has_fix, bool) & (np.nan_to_num(v) > GPS_MOVING_MPS)
    sel = np.flatnonzero((gps.t_s > t0_s) & (gps.t_s <= t1_s))
    for a, b in zip(sel[:-1], sel[1:]):
        if fast[a] and fast[b]:
            return float(gps.t_s[a])
    return None


def find_static_period(data, options=None) -> StaticPeriod | None:
    """The parked period at the start (None: the record starts moving or is too short)."""
    min_s = 30.0 if options is None else options.static_min_s
    imu, gps = data.imu, data.gps
    t = np.asarray(imu.t_s, float)
    given = data.static_period_s
    t0 = float(given[0]) if given is not None else max(float(t[0]), float(gps.t_s[0])
                                                         if gps.t_s.size else float(t[0]))
    sel = t >= t0
    if sel.sum() < 20:
        return None
    t_move, why = imu_still_until(t[sel], np.asarray(imu.rate_dps)[sel],
                                  np.asarray(imu.accel_mps2)[sel])
    t1, source = t_move - MARGIN_S, f"the IMU ({why} at {t_move:.1f} s)"
    notes = []
    if given is not None and float(given[1]) < t1:
        t1, source = float(given[1]), "the end of the recorded parked segment"
    elif given is not None and t1 < float(given[1]) - 1e-6:
        notes.append(f"the IMU moved at {t_move:.1f} s, before the recorded parked segment's "
                     f"end at {float(given[1]):.1f} s: the IMU's end is used")
    g_move = gps_moving_from(gps, t0, t1)
    if g_move is not None:
        notes.append(f"GPS speed above {GPS_MOVING_MPS} m/s at {g_move:.1f} s while the IMU "
                     "was still: the period ends there")
        t1, source = g_move - MARGIN_S, f"the GPS speed (above {GPS_MOVING_MPS} m/s)"
    if t1 - t0 < MIN_USABLE_S:
        return None
    if t1 - t0 < min_s:
        notes.append(f"static period {t1 - t0:.1f} s is shorter than {min_s:g} s: levelling "
                     "and the gyro drift are less certain (their sigmas say how much)")
    return StaticPeriod(t0, t1, source, notes)


def static_from_given(t0_s: float, t1_s: float) -> StaticPeriod:
    return StaticPeriod(float(t0_s), float(t1_s), "the option given")


__all__ = ["StaticPeriod", "find_static_period", "imu_still_until", "static_from_given",
           "MIN_USABLE_S"]
