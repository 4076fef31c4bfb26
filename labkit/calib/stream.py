"""Calibration input of a long session, read from the file block by block (a LazyImu): static
segments reduced to averaged increments as the blocks pass (labkit.calib.reduce), or every
sample gathered when the configuration asks for the full rate."""
from __future__ import annotations

import numpy as np

from labkit.calib.data import CalibInput, calib_segments, input_meta
from labkit.calib.reduce import StaticReducer


def streamed_input(session, config) -> CalibInput:
    imu = session.imu
    n = len(imu)
    last = next(imu.blocks(1, columns=(), start=max(0, n - 1)), None)
    t_last = float(last.t_s[-1]) if last is not None and len(last) else np.nan
    segments = calib_segments(session, t_last)
    nominal = float(session.meta["nominal_rate_hz"])
    if config.static_average_s is not None and segments:
        r = StaticReducer(segments, config.static_average_s, nominal, config.measurement_rate_hz)
        for b in imu.blocks():
            r.add(b.t_s, b.rate_dps, b.accel_mps2)
        meta = input_meta(session, session.site_source, n, r.samples_dropped_duplicate)
        return r.result(session.site, nominal, meta)
    return _full_rate(session, segments, nominal)


def _full_rate(session, segments, nominal) -> CalibInput:
    """Every kept sample in memory (what calib_input keeps), without the columns it does not use."""
    lo = segments[0].t_start_s if segments else -np.inf
    hi = segments[-1].t_end_s if segments else np.inf
    parts, prev_max, dropped = [], -np.inf, 0
    for b in session.imu.blocks():
        t = b.t_s
        run_max = np.maximum.accumulate(np.concatenate([[prev_max], t[:-1]]))
        inc = t > run_max
        dropped += int(np.count_nonzero(~inc))
        if len(t):
            prev_max = max(prev_max, float(t.max()))
        k = inc & (t >= lo) & (t <= hi)
        parts.append((t[k], b.rate_dps[k], b.accel_mps2[k]))
    cat = [np.concatenate([p[i] for p in parts]) if parts else np.empty((0,) if i == 0 else (0, 3))
           for i in range(3)]
    return CalibInput(t_s=cat[0], rate_dps=cat[1], accel_mps2=cat[2], segments=segments,
                      site=session.site, nominal_rate_hz=nominal,
                      meta=input_meta(session, session.site_source, len(session.imu), dropped))
