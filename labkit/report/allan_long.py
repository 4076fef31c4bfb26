"""Allan deviation of a record too long to hold whole (labkit.session.store.LazyImu): one sensor
axis in memory at a time, octave averaging times, the deviation summed in one compiled pass per
tau over the phase data, confidence intervals as for short records (labkit.report.allan_edf).

A sum over whole-record differences (labkit.report.allan, allantools.oadev) forms temporary
arrays of the record's length per tau: on a day at 133 Hz (11.5 M samples) allantools takes
3.7 s of CPU per axis and 460 MB of memory. The compiled sum below is the same sum (NIST SP 1065
eq. 11, stride 1) without the temporaries; tests hold both equal to allantools'.
"""
from __future__ import annotations

import math

import numpy as np
from labkit.core import errors as _errors
from labkit.core.jitcache import tracking_njit
from labkit.report import allan as _allan
from labkit.report.allan import (AXES, MIN_SAMPLES, ONE_SIGMA, AllanCurve, curve_from_deviation,
                                 frequency_to_phase, too_short)

njit = tracking_njit(__file__, _allan.__file__, _errors.__file__)

# A gyro or accelerometer value beyond this cannot come from the unit: the file is damaged.
IMPLAUSIBLE = 1e4


# The sum of squares may be reassociated (summed in SIMD lanes): it then vectorises, 3x faster;
# the result differs from the sequential sum by rounding only (~1e-14 relative).
@njit(error_model="numpy", fastmath={"reassoc", "contract"})
def oadev_phase(phase, m, rate_hz):
    """(deviation, n) at each averaging factor m of phase data x (seconds):
    sigma^2(m tau0) = sum_i (x[i+2m] - 2 x[i+m] + x[i])^2 / (2 n (m tau0)^2), n = N - 2m."""
    dev = np.zeros(m.shape[0])
    ns = np.zeros(m.shape[0], np.int64)
    big = phase.shape[0]
    for j in range(m.shape[0]):
        mj = m[j]
        n = big - 2 * mj
        if n < 1:
            continue
        s = 0.0
        for i in range(n):
            v = phase[i + 2 * mj] - 2.0 * phase[i + mj] + phase[i]
            s += v * v
        dev[j] = math.sqrt(s / (2.0 * n)) / mj * rate_hz
        ns[j] = n
    return dev, ns


def octave_factors(n: int, rate_hz: float) -> np.ndarray:
    """m = 1, 2, 4, ... up to n/4 (past it fewer than ~4 independent clusters), and the m of
    tau = 1 s, where the random walk is read."""
    m_max = max(1, n // 4)
    m = 2 ** np.arange(int(math.log2(m_max)) + 1)
    one_s = round(rate_hz)
    if 1 <= one_s <= m_max:
        m = np.union1d(m, [one_s])
    return m.astype(np.int64)


def allan_octave(y: np.ndarray, rate_hz: float, *, sensor: str, axis: str, unit: str,
                 ci: float = ONE_SIGMA) -> AllanCurve:
    """Overlapping Allan deviation at octave taus with its confidence intervals."""
    y = np.asarray(y, float)
    if not np.isfinite(y).all():
        y = y[np.isfinite(y)]
    n = len(y)
    if n < MIN_SAMPLES:
        return too_short(n, rate_hz, sensor=sensor, axis=axis, unit=unit, ci=ci)
    m = octave_factors(n, rate_hz)
    phase = frequency_to_phase(y, rate_hz)
    dev, ns = oadev_phase(phase, m, float(rate_hz))
    del phase
    ok = ns > 1
    return curve_from_deviation(m[ok] / rate_hz, dev[ok], n, rate_hz, sensor=sensor, axis=axis,
                                unit=unit, ci=ci)


def long_allan_set(imu, start: int, stop: int, path, *, ci: float = ONE_SIGMA) -> dict:
    """allan_set's curves for rows [start, stop) of a LazyImu, one axis read at a time; raises
    SessionError for a value the unit cannot produce."""
    from labkit.core.errors import SessionError

    t = imu.column("t_s", start=start, stop=stop)
    n = len(t)
    rate_hz = (n - 1) / (t[-1] - t[0]) if n > 1 and t[-1] > t[0] else 1.0
    del t
    out = {"rate_hz": float(rate_hz), "gyro": [], "accel": []}
    for sensor, column, unit, name in (("gyro", "rate_dps", "deg/s", "gyro"),
                                       ("accel", "accel_mps2", "m/s^2", "accelerometer")):
        for i, ax in enumerate(AXES):
            y = imu.column(column, axis=i, start=start, stop=stop)
            bad = ~np.isfinite(y) | (np.abs(y) > IMPLAUSIBLE)
            if bad.any():
                k = int(np.argmax(bad))
                raise SessionError(f"{path}: imu: {name} sample {start + k} axis {ax} is "
                                   f"{y[k]!r}: not a value the IMU can produce (damaged file?)")
            out[sensor].append(allan_octave(y, rate_hz, sensor=sensor, axis=ax, unit=unit, ci=ci))
            del y
    return out
