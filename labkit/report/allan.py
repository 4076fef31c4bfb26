"""Overlapping Allan deviation of the IMU's rate and specific-force records, and the noise
coefficients read from it, in the vocabulary of IEEE Std 952 (gyros) / 1293 (accelerometers).

Rate data y_k sampled at f_s is "frequency" data in the time-and-frequency sense (NIST SP 1065;
allantools, the tests' oracle, says the same). For a white-noise rate
(alpha = 0) the Allan deviation falls as tau^-1/2, for bias instability (flicker, alpha = -1) it
is flat, for a rate random walk (alpha = -2) it rises as tau^+1/2:

    sigma(tau) = N / sqrt(tau)          N: angle (velocity) random walk, read at tau = 1 s
    sigma_min  = 0.664 B                B: bias instability (the flat floor)
    sigma(tau) = K sqrt(tau / 3)        K: rate (acceleration) random walk
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.report.allan_edf import chi2_interval, edf_overlapping_allan

FLICKER_FLOOR = 0.664           # sqrt(2 ln 2 / pi): sigma_min / B for flicker noise (IEEE 952 C.1)
SECONDS_PER_HOUR = 3600.0
ONE_SIGMA = math.erf(1 / math.sqrt(2))

AXES = ("x", "y", "z")


@dataclass
class AllanCurve:
    """Allan deviation of one sensor axis over a list of averaging times."""

    sensor: str                   # "gyro" (deg/s) or "accel" (m/s^2)
    axis: str
    unit: str
    tau_s: np.ndarray
    adev: np.ndarray
    lo: np.ndarray                # confidence interval at `ci`
    hi: np.ndarray
    ci: float
    n_samples: int
    rate_hz: float
    coefficients: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"sensor": self.sensor, "axis": self.axis, "unit": self.unit,
                "tau_s": self.tau_s.tolist(), "adev": self.adev.tolist(),
                "ci_low": self.lo.tolist(), "ci_high": self.hi.tolist(), "ci_level": self.ci,
                "n_samples": self.n_samples, "rate_hz": self.rate_hz,
                "coefficients": self.coefficients}


def averaging_factors(n: int, rate_hz: float, per_decade: int = 8) -> np.ndarray:
    """Cluster sizes m, log-spaced from 1 to n/4 (beyond, fewer than ~4 independent clusters),
    always including m = round(rate_hz) so that tau = 1 s is a point of the curve."""
    m_max = max(1, n // 4)
    decades = math.log10(m_max) if m_max > 1 else 0.0
    m = np.unique(np.round(np.logspace(0, decades, max(2, int(per_decade * decades) + 1))))
    one_s = round(rate_hz)
    if 1 <= one_s <= m_max:
        m = np.union1d(m, [one_s])
    return m.astype(int)


def local_alpha(tau_s: np.ndarray, adev: np.ndarray) -> np.ndarray:
    """Power-law noise exponent per point from the local log-log slope mu of the deviation:
    sigma ~ tau^mu  ->  alpha = -1 - 2 mu (frequency data), rounded and kept in [-2, 2]."""
    if len(tau_s) < 2:
        return np.zeros(len(tau_s), int)
    slope = np.gradient(np.log(adev), np.log(tau_s))
    return np.clip(np.round(-1.0 - 2.0 * slope), -2, 2).astype(int)


MIN_SAMPLES = 8     # fewer make no Allan deviation worth plotting


def too_short(n: int, rate_hz: float, *, sensor: str, axis: str, unit: str,
              ci: float) -> AllanCurve:
    """The empty curve of a record of n < MIN_SAMPLES samples, saying so."""
    empty = np.empty(0)
    return AllanCurve(sensor, axis, unit, empty, empty, empty, empty, ci, n, rate_hz,
                      {"note": f"record too short for an Allan deviation ({n} samples)"})


def frequency_to_phase(y: np.ndarray, rate_hz: float) -> np.ndarray:
    """Phase data of frequency data: the mean removed, summed and times tau0, a 0 first (NIST SP
    1065 eq. 18), in one array of the record's length."""
    phase = np.empty(len(y) + 1)
    phase[0] = 0.0
    rest = phase[1:]
    np.subtract(y, np.nanmean(y), out=rest)
    np.cumsum(rest, out=rest)
    rest *= 1.0 / float(rate_hz)
    return phase


def overlapping_deviation(phase: np.ndarray, m: np.ndarray, rate_hz: float) -> np.ndarray:
    """Overlapping Allan deviation at each averaging factor m (NIST SP 1065 eq. 11, stride 1):
    sigma^2(m tau0) = sum_i (x[i+2m] - 2 x[i+m] + x[i])^2 / (2 n (m tau0)^2), n = N - 2m."""
    dev = np.empty(len(m))
    for j, mj in enumerate(m):
        mj = int(mj)
        v = phase[2 * mj:] - 2.0 * phase[mj:-mj] + phase[:-2 * mj]
        dev[j] = math.sqrt(np.dot(v, v) / (2.0 * len(v))) / mj * rate_hz
    return dev


def allan_curve(y: np.ndarray, rate_hz: float, *, sensor: str, axis: str, unit: str,
                ci: float = ONE_SIGMA, per_decade: int = 8) -> AllanCurve:
    """Overlapping Allan deviation of a uniformly sampled record with Greenhall's equivalent
    degrees of freedom (noise type from the local slope) and chi-square confidence intervals."""
    y = np.asarray(y, float)
    y = y[np.isfinite(y)]
    n = len(y)
    if n < MIN_SAMPLES:
        return too_short(n, rate_hz, sensor=sensor, axis=axis, unit=unit, ci=ci)
    m = averaging_factors(n, rate_hz, per_decade)
    adev = overlapping_deviation(frequency_to_phase(y, rate_hz), m, rate_hz)
    return curve_from_deviation(m / rate_hz, adev, n, rate_hz, sensor=sensor, axis=axis,
                                unit=unit, ci=ci)


def curve_from_deviation(tau, adev, n: int, rate_hz: float, *, sensor: str, axis: str, unit: str,
                         ci: float = ONE_SIGMA) -> AllanCurve:
    """The AllanCurve of computed overlapping deviations: confidence intervals from Greenhall's
    equivalent degrees of freedom (noise type from the local slope), noise coefficients."""
    keep = adev > 0
    tau, adev = tau[keep], adev[keep]
    m_used = np.round(tau * rate_hz).astype(int)
    alphas = local_alpha(tau, adev)
    edf = np.array([edf_overlapping_allan(a, mm, n + 1) for mm, a in zip(m_used, alphas)])
    lo, hi = chi2_interval(adev, edf, ci)
    curve = AllanCurve(sensor, axis, unit, tau, adev, lo, hi, ci, n, float(rate_hz))
    curve.coefficients = noise_coefficients(curve)
    return curve


def _loglog_at(tau_s, adev, tau0):
    """sigma(tau0) by log-log interpolation; None outside the curve."""
    if len(tau_s) == 0 or not tau_s[0] <= tau0 <= tau_s[-1]:
        return None
    return float(np.exp(np.interp(math.log(tau0), np.log(tau_s), np.log(adev))))


def noise_coefficients(c: AllanCurve) -> dict:
    """Random walk at tau = 1 s, bias instability = minimum / 0.664, rate random walk from the
    points past the minimum that rise as tau^+1/2 (absent when the record ends before)."""
    if len(c.tau_s) == 0:
        return {}
    tau, adev = c.tau_s, c.adev
    i_min = int(np.argmin(adev))
    n_1s = _loglog_at(tau, adev, 1.0)                   # sigma(1 s) = N / sqrt(1 s)
    b = float(adev[i_min]) / FLICKER_FLOOR
    b_lo, b_hi = float(c.lo[i_min]) / FLICKER_FLOOR, float(c.hi[i_min]) / FLICKER_FLOOR
    slope = np.gradient(np.log(adev), np.log(tau)) if len(tau) > 1 else np.zeros(1)
    # +1/2 slope past the floor; m >= 10 where a sampled random walk follows K sqrt(tau/3)
    # (exactly K^2 tau (2 m^2 + 1) / (6 m^2))
    rising = [k for k in range(i_min, len(tau)) if slope[k] > 0.3 and tau[k] * c.rate_hz >= 9.5]
    k_rrw = float(np.median(adev[rising] * np.sqrt(3.0 / tau[rising]))) if rising else None
    # a floor at the last point means the record is too short to show the floor for sure
    floor_reached = i_min < len(tau) - 1
    if c.sensor == "gyro":
        out = {
            "angle_random_walk_dps_rtHz": n_1s,                       # (deg/s)/sqrt(Hz) = deg/sqrt(s)
            "angle_random_walk_deg_rthr": None if n_1s is None else n_1s * 60.0,
            "bias_instability_dps": b,
            "bias_instability_deg_hr": b * SECONDS_PER_HOUR,
            "bias_instability_ci_dps": [b_lo, b_hi],
            "rate_random_walk_dps_rts": k_rrw,                        # (deg/s)/sqrt(s)
            "rate_random_walk_deg_hr_rthr": None if k_rrw is None else k_rrw * SECONDS_PER_HOUR * 60.0,
        }
    else:
        out = {
            "velocity_random_walk_mps2_rtHz": n_1s,                   # (m/s^2)/sqrt(Hz) = m/s/sqrt(s)
            "velocity_random_walk_mps_rthr": None if n_1s is None else n_1s * 60.0,
            "bias_instability_mps2": b,
            "bias_instability_mg": b / 9.80665 * 1e3,
            "bias_instability_ci_mps2": [b_lo, b_hi],
            "acceleration_random_walk_mps2_rts": k_rrw,              # (m/s^2)/sqrt(s)
        }
    out.update({"bias_instability_tau_s": float(tau[i_min]), "floor_reached": floor_reached})
    return out


def allan_set(t_s: np.ndarray, rate_dps: np.ndarray, accel_mps2: np.ndarray, *,
              ci: float = ONE_SIGMA, per_decade: int = 8) -> dict:
    """Curves for the six sensor axes of one record: {"gyro": [x, y, z], "accel": [x, y, z],
    "rate_hz": actual sample rate}. The rate is the record's own (samples over span), not the
    nominal one, so tau is in true seconds."""
    t_s = np.asarray(t_s, float)
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0]) if len(t_s) > 1 and t_s[-1] > t_s[0] else 1.0
    out = {"rate_hz": float(rate_hz), "gyro": [], "accel": []}
    for i, ax in enumerate(AXES):
        out["gyro"].append(allan_curve(rate_dps[:, i], rate_hz, sensor="gyro", axis=ax,
                                       unit="deg/s", ci=ci, per_decade=per_decade))
        out["accel"].append(allan_curve(accel_mps2[:, i], rate_hz, sensor="accel", axis=ax,
                                        unit="m/s^2", ci=ci, per_decade=per_decade))
    return out


# Column heads and units for the report's Allan table, IEEE Std 952 / 1293 terms.
TABLE_ROWS = {
    "gyro": (("angle random walk", "angle_random_walk_deg_rthr", "deg/&radic;h"),
             ("bias instability", "bias_instability_deg_hr", "deg/h"),
             ("rate random walk", "rate_random_walk_deg_hr_rthr", "deg/h/&radic;h")),
    "accel": (("velocity random walk", "velocity_random_walk_mps_rthr", "m/s/&radic;h"),
              ("bias instability", "bias_instability_mg", "mg"),
              ("acceleration random walk", "acceleration_random_walk_mps2_rts",
               "m/s<sup>2</sup>/&radic;s")),
}


def in_run_wander(coefficients: dict) -> float | None:
    """The bias wander a record resolves: the non-white part of the Allan variance at its
    floor, sqrt(sigma_min^2 - N^2 / tau_min) (N the white-noise coefficient read at 1 s).
    Flicker keeps it flat at longer averaging times, so it is the wander to expect between the
    means of two records of any length; a wander slower than the record (a bias that walks
    over hours) does not show in it. None without the coefficients."""
    b = coefficients.get("bias_instability_dps", coefficients.get("bias_instability_mps2"))
    n = coefficients.get("angle_random_walk_dps_rtHz",
                         coefficients.get("velocity_random_walk_mps2_rtHz"))
    tau = coefficients.get("bias_instability_tau_s")
    if b is None or n is None or not tau:
        return None
    floor = FLICKER_FLOOR * b
    return math.sqrt(max(floor ** 2 - n ** 2 / tau, 0.0))
