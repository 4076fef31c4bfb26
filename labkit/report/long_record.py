"""What the report needs of a long record (labkit.session.store.LazyImu), read block by block:
the sample-interval statistics, a decimated temperature trace, the rows of the Allan record."""
from __future__ import annotations

import math

import numpy as np


class _Moments:
    """Count, mean and sum of squared deviations, merged block by block (Chan et al.), so a
    small spread about a large mean keeps its digits."""

    def __init__(self):
        self.n, self.mean, self.m2 = 0, 0.0, 0.0

    def add(self, x: np.ndarray) -> None:
        k = x.size
        if not k:
            return
        mu = float(x.mean())
        m2 = float(((x - mu) ** 2).sum())
        d = mu - self.mean
        tot = self.n + k
        self.mean += d * k / tot
        self.m2 += m2 + d * d * self.n * k / tot
        self.n = tot

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else math.nan


def interval_stats(imu, nominal_rate_hz: float | None) -> dict:
    """The keys data_quality reports for the sample times, over the whole record in blocks."""
    dt_m, lat_m = _Moments(), _Moments()
    t_first = t_last = None
    dt_max, dt_min, non_inc, gaps = -math.inf, math.inf, 0, 0
    gap_s = 1.5 / nominal_rate_hz if nominal_rate_hz else math.inf
    for b in imu.blocks(columns=("t_host_s",)):
        t = b.t_s
        if not len(t):
            continue
        dt = np.diff(t if t_last is None else np.concatenate([[t_last], t]))
        t_first = float(t[0]) if t_first is None else t_first
        t_last = float(t[-1])
        lat_m.add(b.t_host_s - t)
        if dt.size:
            dt_m.add(dt)
            dt_max, dt_min = max(dt_max, float(dt.max())), min(dt_min, float(dt.min()))
            non_inc += int((dt <= 0).sum())
            gaps += int((dt > gap_s).sum())
    n = len(imu)
    span = t_last - t_first
    actual = (n - 1) / span if span > 0 else math.nan
    expected = round(span * nominal_rate_hz) + 1 if nominal_rate_hz else n
    return {"duration_s": span, "actual_rate_hz": actual,
            "rate_error_pct": 100 * (actual / nominal_rate_hz - 1) if nominal_rate_hz else None,
            "dt_mean_ms": 1e3 * dt_m.mean, "dt_jitter_ms": 1e3 * dt_m.std,
            "dt_max_ms": 1e3 * dt_max, "dt_min_ms": 1e3 * dt_min,
            "non_increasing": non_inc, "gaps": gaps if nominal_rate_hz else 0,
            "missing_samples": max(0, int(expected - n)),
            "host_latency_mean_ms": 1e3 * lat_m.mean, "host_latency_std_ms": 1e3 * lat_m.std}


def decimated(imu, column: str, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, mean of the column) over consecutive runs of samples: at most max_points of them."""
    n = len(imu)
    k = max(1, math.ceil(n / max_points))
    ts, ys = [], []
    carry_t = carry_y = None
    for b in imu.blocks(columns=(column,)):
        t, y = b.t_s, getattr(b, column)
        if carry_t is not None:
            t, y = np.concatenate([carry_t, t]), np.concatenate([carry_y, y])
        whole = len(t) // k * k
        if whole:
            ts.append(t[:whole].reshape(-1, k).mean(axis=1))
            ys.append(y[:whole].reshape(-1, k).mean(axis=1))
        carry_t, carry_y = t[whole:], y[whole:]
    if carry_t is not None and len(carry_t):
        ts.append(carry_t.mean(keepdims=True))
        ys.append(carry_y.mean(keepdims=True))
    return (np.concatenate(ts), np.concatenate(ys)) if ts else (np.empty(0), np.empty(0))


def allan_rows(imu, segments, kinds=("static", "rate")) -> tuple[int, int, str]:
    """Rows [start, stop) of the longest static calibration segment (else the longest rate
    segment) and a note saying which: _allan_record's choice, as a row range."""
    segs = [g for g in segments if g.kind in kinds]
    n = len(imu)
    if not segs:
        return 0, n, "whole record (no calibration segment)"
    t = imu.t_s
    t_max = float(t.max()) if n else 0.0

    def end(g):
        return g.t_end_s if np.isfinite(g.t_end_s) else t_max

    best = max(segs, key=lambda g: (g.kind == "static", end(g) - g.t_start_s))
    inside = np.flatnonzero((t >= best.t_start_s) & (t <= end(best)))
    start, stop = (int(inside[0]), int(inside[-1]) + 1) if inside.size else (0, 0)
    return start, stop, f"segment '{best.label}' ({best.kind}, {end(best) - best.t_start_s:.0f} s)"
