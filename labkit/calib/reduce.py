"""Averaged increments for long static records, built while the samples stream past.

Inside a static segment the filter's inputs are a constant (gravity, Earth rate, the biases)
plus white noise, so the mean of the inputs over an interval of m samples carries everything
the samples say about the biases (for a constant in white noise the mean is a sufficient
statistic). The reduction replaces each interval by one sample: its time is the interval's last
sample, its value the mean of the inputs over the interval, taken exactly as the full-rate
filter integrates them (trapezoid rule between consecutive samples), held constant over the
filter's one step across the interval. The process noise needs no change: the filter's Q is the
white-noise PSD times the step, which over the interval's step is the variance of the integrated
noise. The full-rate filter updates with the static reference at every sample (or at its
measurement rate); the interval's one update stands for those k updates, made with R / k.

Samples outside static segments (the table moving, a rate segment) and the first sample of each
static segment pass through unchanged, so every step between segments is the full-rate one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.calib.data import CalibInput, Segment

_BIN_BITS = 40              # bin key = segment << 40 | interval number within the segment


@dataclass
class _Carry:
    """What one block leaves for the next: the previous sample and an unfinished interval."""

    t: float | None = None
    g: np.ndarray | None = None
    a: np.ndarray | None = None
    ordinal: int = 0                                   # kept samples so far
    prev_max: float = -math.inf
    first_ordinal: dict = field(default_factory=dict)  # static segment -> ordinal of its first
    key: int = -1                                      # interval left open by the last block
    sums: np.ndarray | None = None                     # trapezoid sums of that interval (6,)
    span: float = 0.0
    count: int = 0
    updates: int = 0
    t_end: float = 0.0
    t_first: float | None = None                       # first kept sample (update schedule)
    upd_bin: int | None = None                         # last measurement-rate bin updated


class StaticReducer:
    """Feed blocks of samples in time order with `add`; `result()` is the reduced CalibInput.

    segments: the calibration segments (labkit.calib.data.Segment); samples before the first
    one's start and after the last one's end are left out, as calib_input does, and so are
    samples whose time does not increase (a polled unit's repeated answer).
    """

    def __init__(self, segments: list[Segment], interval_s: float, nominal_rate_hz: float,
                 measurement_rate_hz: float | None = None):
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self.segments = sorted(segments, key=lambda s: s.t_start_s)
        self.m = max(1, int(round(interval_s * nominal_rate_hz)))
        self.interval_s = interval_s
        self.measurement_rate_hz = measurement_rate_hz
        self.t_lo = self.segments[0].t_start_s if self.segments else -math.inf
        self.t_hi = self.segments[-1].t_end_s if self.segments else math.inf
        self._c = _Carry()
        self._out: list[tuple] = []
        self.samples_seen = 0
        self.samples_dropped_duplicate = 0
        self.samples_kept = 0

    # -- per block ----------------------------------------------------------------------------
    def add(self, t_s, rate_dps, accel_mps2) -> None:
        t = np.asarray(t_s, float)
        self.samples_seen += t.size
        if not t.size:
            return
        c = self._c
        run_max = np.maximum.accumulate(np.concatenate([[c.prev_max], t[:-1]]))
        increasing = t > run_max
        self.samples_dropped_duplicate += int(np.count_nonzero(~increasing))
        c.prev_max = max(c.prev_max, float(t.max()))
        keep = increasing & (t >= self.t_lo) & (t <= self.t_hi)
        if not keep.any():
            return
        t = t[keep]
        y = np.hstack([np.asarray(rate_dps, float)[keep], np.asarray(accel_mps2, float)[keep]])
        n = t.size
        self.samples_kept += n
        ordinal = c.ordinal + np.arange(n)
        seg, covered = self._segment_of(t)
        key = np.full(n, -1, np.int64)
        for i, s in enumerate(self.segments):
            if s.kind != "static":
                continue
            inside = np.flatnonzero(seg == i)
            if not inside.size:
                continue
            first = c.first_ordinal.setdefault(i, int(ordinal[inside[0]]))
            p = ordinal[inside] - first - 1            # the segment's first sample passes through
            binned = p >= 0
            key[inside[binned]] = (i << _BIN_BITS) | (p[binned] // self.m)
        upd = self._schedule(t, covered)
        # the full-rate filter's input over the step into each sample: trapezoid of the two ends
        t_prev = np.concatenate([[t[0] if c.t is None else c.t], t[:-1]])
        y_prev = np.vstack([y[:1] if c.g is None else np.r_[c.g, c.a][None], y[:-1]])
        dt = t - t_prev
        inc = 0.5 * (y_prev + y) * dt[:, None]
        c.t, c.g, c.a = float(t[-1]), y[-1, :3].copy(), y[-1, 3:].copy()
        c.ordinal += n
        self._emit(t, y, key, inc, dt, upd)

    def _segment_of(self, t):
        """Index of the segment holding each sample (-1: none; the first listed wins)."""
        seg = np.full(t.size, -1)
        for i, s in enumerate(self.segments):
            seg[(seg < 0) & (t >= s.t_start_s) & (t <= s.t_end_s)] = i
        return seg, seg >= 0

    def _schedule(self, t, covered):
        """The samples the full-rate filter updates at (labkit.calib.models.measurement_schedule
        over the whole record, one block at a time)."""
        c = self._c
        if c.t_first is None:
            c.t_first = float(t[0])
        if self.measurement_rate_hz is None:
            return covered.astype(np.int64)
        b = np.floor((t - c.t_first) * self.measurement_rate_hz + 1e-9).astype(np.int64)
        idx = np.flatnonzero(covered)
        upd = np.zeros(t.size, np.int64)
        if idx.size:
            bb = b[idx]
            prev = np.concatenate([[c.upd_bin if c.upd_bin is not None else bb[0] - 1], bb[:-1]])
            upd[idx[bb != prev]] = 1
            c.upd_bin = int(bb[-1])
        return upd

    def _emit(self, t, y, key, inc, dt, upd):
        """One output row per pass-through sample and per finished interval; the last interval
        of a block may go on in the next one."""
        c = self._c
        n = t.size
        passthru = key < 0
        run_key = np.where(passthru, -2 - np.arange(n), key)       # pass-through: own run each
        starts = np.flatnonzero(np.concatenate([[True], run_key[1:] != run_key[:-1]]))
        ends = np.r_[starts[1:], n] - 1
        sums = np.add.reduceat(inc, starts, axis=0)
        span = np.add.reduceat(dt, starts)
        counts = np.diff(np.r_[starts, n])
        updates = np.add.reduceat(upd, starts)
        rows = []
        for j, (s0, s1) in enumerate(zip(starts, ends)):
            k = int(key[s0])
            continues = j == 0 and c.key >= 0 and k == c.key
            if c.key >= 0 and not continues:      # the interval the last block left open ended
                rows.append(self._close_carry())
            if k < 0:
                rows.append((t[s1], y[s1], False, float(upd[s1]), 1))
                continue
            sm, sp, cnt, nu = sums[j], float(span[j]), int(counts[j]), int(updates[j])
            if continues:
                sm, sp, cnt, nu = sm + c.sums, sp + c.span, cnt + c.count, nu + c.updates
                c.key = -1
            if j == len(starts) - 1:                  # may go on in the next block
                c.key, c.sums, c.span, c.count, c.updates, c.t_end = k, sm, sp, cnt, nu, t[s1]
                continue
            rows.append((t[s1], sm / sp, True, float(nu), cnt))
        if rows:
            self._out.append(rows)

    def _close_carry(self):
        c = self._c
        row = (c.t_end, c.sums / c.span, True, float(c.updates), c.count)
        c.key, c.sums, c.span, c.count, c.updates = -1, None, 0.0, 0, 0
        return row

    # -- the end --------------------------------------------------------------------------------
    def result(self, site, nominal_rate_hz: float, meta: dict | None = None) -> CalibInput:
        if self._c.key >= 0:
            self._out.append([self._close_carry()])
        rows = [r for block in self._out for r in block]
        n = len(rows)
        t = np.array([r[0] for r in rows], float)
        y = np.array([r[1] for r in rows], float).reshape(n, 6)
        data = CalibInput(
            t_s=t, rate_dps=y[:, :3].copy(), accel_mps2=y[:, 3:].copy(),
            segments=self.segments, site=site, nominal_rate_hz=nominal_rate_hz,
            meta=dict(meta or {}))
        data.hold = np.array([r[2] for r in rows], bool)
        data.r_weight = np.array([r[3] for r in rows], float)
        represented = int(sum(r[4] for r in rows))
        data.meta.update({
            "reduction": {"method": "static intervals averaged", "interval_s": self.interval_s,
                          "samples_per_interval": self.m, "intervals": int(data.hold.sum()),
                          "rows_in_filter": n, "samples_represented": represented}})
        return data


def reduce_input(data: CalibInput, interval_s: float,
                 measurement_rate_hz: float | None = None) -> CalibInput:
    """An in-memory CalibInput with its static segments reduced (the streaming path's twin)."""
    r = StaticReducer(data.segments, interval_s, data.nominal_rate_hz, measurement_rate_hz)
    r.add(data.t_s, data.rate_dps, data.accel_mps2)
    return r.result(data.site, data.nominal_rate_hz, data.meta)
