"""What a plot of a growing record keeps, in memory that does not grow with the record.

`MinMaxBins` holds at most `capacity` bins of `width` consecutive samples; each bin keeps, per
column, its smallest and largest value and when they occurred, so a line through them draws
every excursion of the full-rate record (min/max decimation). When the bins are full,
neighbours merge and the width doubles. `Stride` keeps every k-th sample instead (a track on a
map, where a min and max of each coordinate would not be a point that was visited).

Both count their merges in `gen`: whoever copied bins out of an earlier generation takes them
all again; within one generation only bins from `stable` on change.
"""
from __future__ import annotations

import numpy as np


class MinMaxBins:
    def __init__(self, ncols: int, capacity: int = 1500):
        if capacity < 4:
            raise ValueError("capacity must be at least 4 bins")
        self.ncols, self.capacity = ncols, capacity
        self.width = 1                 # samples per full bin
        self.n = 0                     # bins in use; only the last may hold fewer than width
        self.rows = 0                  # samples taken
        self.gen = 0
        self.t_first = np.empty(capacity)
        self.t_last = np.empty(capacity)
        self.count = np.zeros(capacity, np.int64)
        self.vmin = np.empty((capacity, ncols))
        self.tmin = np.empty((capacity, ncols))
        self.vmax = np.empty((capacity, ncols))
        self.tmax = np.empty((capacity, ncols))

    @property
    def stable(self) -> int:
        """Bins that no later sample changes (until the next merge)."""
        if self.n and self.count[self.n - 1] < self.width:
            return self.n - 1
        return self.n

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        """Samples in time order: t (k,), v (k, ncols)."""
        t = np.asarray(t, float)
        v = np.asarray(v, float).reshape(len(t), self.ncols)
        k = len(t)
        if not k:
            return
        while self.n + -(-k // self.width) + 1 > self.capacity:
            self._merge()
        i = 0
        if self.n and self.count[self.n - 1] < self.width:
            i = int(min(self.width - self.count[self.n - 1], k))
            self._combine_into(self.n - 1, _stats(t[:i], v[:i], i))
        full = (k - i) // self.width * self.width
        if full:
            self._put(_stats(t[i:i + full], v[i:i + full], self.width))
        if i + full < k:
            self._put(_stats(t[i + full:], v[i + full:], k - i - full))
        self.rows += k

    def points(self, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Bins [start, n) as two points each, in time order: times and values, both
        (2 * (n - start), ncols)."""
        sl = slice(start, self.n)
        first_min = self.tmin[sl] <= self.tmax[sl]
        ta = np.where(first_min, self.tmin[sl], self.tmax[sl])
        tb = np.where(first_min, self.tmax[sl], self.tmin[sl])
        va = np.where(first_min, self.vmin[sl], self.vmax[sl])
        vb = np.where(first_min, self.vmax[sl], self.vmin[sl])
        m = self.n - start
        t2, v2 = np.empty((2 * m, self.ncols)), np.empty((2 * m, self.ncols))
        t2[0::2], t2[1::2], v2[0::2], v2[1::2] = ta, tb, va, vb
        return t2, v2

    def rows_between(self, t0: float, t1: float) -> tuple[int, int]:
        """Sample rows [a, b) that cover the times [t0, t1] (to within one bin each side)."""
        i0 = int(np.searchsorted(self.t_last[:self.n], t0))
        i1 = int(np.searchsorted(self.t_first[:self.n], t1, side="right"))
        return min(i0 * self.width, self.rows), min(i1 * self.width, self.rows)

    def bins_between(self, t0: float, t1: float) -> tuple[int, int]:
        i0 = int(np.searchsorted(self.t_last[:self.n], t0))
        return i0, max(i0, int(np.searchsorted(self.t_first[:self.n], t1, side="right")))

    def bin_of(self, t: float, right: bool = False) -> int:
        """The bin holding the first sample at or after t (after t, with right=True)."""
        return int(np.searchsorted(self.t_last[:self.n], t, side="right" if right else "left"))

    def last_time(self) -> float | None:
        return float(self.t_last[self.n - 1]) if self.n else None

    # -- internals -----------------------------------------------------------------------
    def _put(self, st: dict) -> None:
        m = len(st["count"])
        sl = slice(self.n, self.n + m)
        for name in ("t_first", "t_last", "count", "vmin", "tmin", "vmax", "tmax"):
            getattr(self, name)[sl] = st[name]
        self.n += m

    def _combine_into(self, i: int, st: dict) -> None:
        """Bin i and the later samples `st` (one bin's worth) as one bin."""
        lower = st["vmin"][0] < self.vmin[i]
        self.vmin[i] = np.where(lower, st["vmin"][0], self.vmin[i])
        self.tmin[i] = np.where(lower, st["tmin"][0], self.tmin[i])
        higher = st["vmax"][0] > self.vmax[i]
        self.vmax[i] = np.where(higher, st["vmax"][0], self.vmax[i])
        self.tmax[i] = np.where(higher, st["tmax"][0], self.tmax[i])
        self.t_last[i] = st["t_last"][0]
        self.count[i] += st["count"][0]

    def _merge(self) -> None:
        """Neighbouring bins (2j, 2j + 1) into one: half as many bins, twice as wide."""
        n, h = self.n, (self.n + 1) // 2
        a, b = np.arange(0, n - 1, 2), np.arange(1, n, 2)
        lower = self.vmin[b] < self.vmin[a]
        higher = self.vmax[b] > self.vmax[a]
        pairs = len(b)
        self.vmin[:pairs] = np.where(lower, self.vmin[b], self.vmin[a])
        self.tmin[:pairs] = np.where(lower, self.tmin[b], self.tmin[a])
        self.vmax[:pairs] = np.where(higher, self.vmax[b], self.vmax[a])
        self.tmax[:pairs] = np.where(higher, self.tmax[b], self.tmax[a])
        self.t_first[:pairs] = self.t_first[a]
        self.t_last[:pairs] = self.t_last[b]
        self.count[:pairs] = self.count[a] + self.count[b]
        if n % 2:                       # the last bin has no partner: it moves down alone
            for name in ("t_first", "t_last", "count", "vmin", "tmin", "vmax", "tmax"):
                arr = getattr(self, name)
                arr[pairs] = arr[n - 1]
        self.n, self.width = h, 2 * self.width
        self.gen += 1


def _stats(t: np.ndarray, v: np.ndarray, width: int) -> dict:
    """Per bin of `width` consecutive rows (len(t) a multiple of width): first and last time,
    count, and per column the min and max with their times. NaN is never a min or a max."""
    m = len(t) // width
    tb = t.reshape(m, width)
    vb = v.reshape(m, width, -1)
    lo = np.where(np.isnan(vb), np.inf, vb).argmin(axis=1)
    hi = np.where(np.isnan(vb), -np.inf, vb).argmax(axis=1)
    rows = np.arange(m)[:, None]
    return {"t_first": tb[:, 0], "t_last": tb[:, -1], "count": np.full(m, width),
            "vmin": vb[rows, lo, np.arange(vb.shape[2])], "tmin": tb[rows, lo],
            "vmax": vb[rows, hi, np.arange(vb.shape[2])], "tmax": tb[rows, hi]}


class Stride:
    """Every `stride`-th sample of a record (stride doubling when `capacity` are held)."""

    def __init__(self, ncols: int, capacity: int = 2000):
        self.ncols, self.capacity = ncols, capacity
        self.stride = 1
        self.n = 0
        self.rows = 0
        self.gen = 0
        self.t = np.empty(capacity)
        self.v = np.empty((capacity, ncols))

    @property
    def stable(self) -> int:
        return self.n

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        t = np.asarray(t, float)
        v = np.asarray(v, float).reshape(len(t), self.ncols)
        idx = self.rows + np.arange(len(t))
        self.rows += len(t)
        while True:
            keep = np.flatnonzero(idx % self.stride == 0)
            if self.n + len(keep) <= self.capacity:
                break
            half = (self.n + 1) // 2        # held samples 0, 2, 4, ...: every 2 x stride rows
            self.t[:half], self.v[:half] = self.t[:self.n:2], self.v[:self.n:2]
            self.n, self.stride = half, 2 * self.stride
            self.gen += 1
        self.t[self.n:self.n + len(keep)] = t[keep]
        self.v[self.n:self.n + len(keep)] = v[keep]
        self.n += len(keep)

    def points(self, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        return self.t[start:self.n], self.v[start:self.n]
