"""The IMU400CD's sample times from its counter: unwrapping from evidence, and the clock's fit.

The unit's time field is a free-running counter whose tick and rollover are unknown
(docs/imu400.md); how many whole wraps lie between two samples is read from three kinds of
evidence, never guessed from one counter step:

- the bytes: a continuous stream sends one 18-byte packet per sample, so the byte gap between
  two good packets counts the sample intervals between them (a packet lost to a bad checksum or
  a dropped byte leaves its bytes behind; only an overrun of the host's buffer loses them);
- the nominal rate: consecutive samples of a stream are one interval apart (polled: one poll);
- the receive times: the last sample of a read was sent before the read, and not longer before
  it than the read latency bound.

`CounterUnwrapper.extend` takes every step of a read, resolves the steps inside it from the
bytes and the nominal rate, and then the step into it so that the read's last sample falls
where its receive time allows. When more than one whole-wrap count fits the receive times the
one the bytes and the nominal rate give is taken and the read is flagged AMBIGUOUS; when none
of them agrees with the nominal choice the receive times win and the read is flagged CONFLICT.

`fit_clock_envelope` fits t = offset + tick * counter under the receive times (a read arrives
after its last sample, never before: the line lies under the points, not through them) and says
whether the line is to be trusted: refused when a stretch of the record has no read within the
latency bound of it, or when more than a few reads lie before it.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from labkit.instruments.imu400_codec import PACKET_LEN, fit_clock_model

COUNTER_ROLLOVER = 1 << 16          # the 16-bit field's; a unit's entry may say otherwise
READ_LATENCY_MAX_S = 0.25           # a loaded PC, a USB adapter's latency timer: the bound
FLAG_OK, FLAG_AMBIGUOUS, FLAG_CONFLICT = 0, 1, 2
FLAG_WORDS = ("evidence agrees", "several wrap counts fit the receive times: nominal rate chose",
              "the receive times overruled the bytes and the nominal rate")
_FLOOR_MEMORY_S = 60.0              # the latency floor is the least latency of this long
_FLOOR_BIN_S = 0.5
_EARLY_FRACTION_MAX = 0.01          # reads allowed before the fitted line (clock noise)
_LEARN_STEPS = 16                   # steps of one interval that give the first tick
TICK_TOLERANCE = 0.02               # a unit's rate may be this far off its nominal one


@dataclass
class UnwrapStats:
    reads: int = 0
    ambiguous_reads: int = 0
    conflict_reads: int = 0
    lost_intervals: int = 0          # sample intervals the bytes or times say were not received
    steps: int = 0                   # sample-to-sample steps seen with a known tick
    off_nominal_steps: int = 0       # ..whose length is not a whole number of intervals

    def to_dict(self) -> dict:
        return {"reads": self.reads, "ambiguous_reads": self.ambiguous_reads,
                "conflict_reads": self.conflict_reads, "lost_intervals": self.lost_intervals,
                "steps": self.steps, "off_nominal_steps": self.off_nominal_steps}

    def inconsistency(self, fraction_max: float = 0.05) -> str:
        """Why the counter cannot be trusted against the nominal rate, or ''."""
        if self.steps >= 20 and self.off_nominal_steps > fraction_max * self.steps:
            return (f"{self.off_nominal_steps} of {self.steps} counter steps are not a whole "
                    "number of sample intervals: the counter wraps faster than its tick could "
                    "be learnt (give the unit's counter_tick_s) or it is not a time counter")
        return ""


class CounterUnwrapper:
    """The counter of one stream continued past its wraps, read by read.

    interval_s: the stream's nominal sample interval (1 / native rate continuous, 1 / poll rate
    polled). continuous: the byte gaps count intervals (polled replies come one per poll, so
    they do not). tick_s: the tick if known (a unit entry's), else learnt from the stream: from
    steps of one byte-counted interval (continuous; needs a wrap slower than one sample), or
    from the first polls. latency_max_s: how late a read may come after its last sample."""

    def __init__(self, interval_s: float, *, continuous: bool = True,
                 rollover: int = COUNTER_ROLLOVER, tick_s: float | None = None,
                 latency_max_s: float = READ_LATENCY_MAX_S):
        self.interval_s = float(interval_s)
        self.continuous = bool(continuous)
        self.rollover = int(rollover)
        self.tick_s = tick_s
        self.latency_max_s = float(latency_max_s)
        self.stats = UnwrapStats()
        self.c_last: int | None = None       # extended counter of the last sample so far
        self.t_last_rx: float | None = None
        self.off_last: int | None = None     # stream byte offset of its packet
        self._learn_steps: list[int] = []    # one-interval steps (continuous)
        self._learn_t: list[tuple[int, float]] = []   # (extended counter, receive time), polled
        self._floor: deque = deque()         # (bin, counter, receive time): least latency per bin
        self.note = ""                       # what the stream's evidence could not settle
        self.tick_learnt_from_bytes = False
        self._floor_a = math.inf
        self._floor_tick: float | None = None  # the tick _floor_a was computed with
        self._resume = False                 # the next step spans a pause of the stream

    def new_stream(self, interval_s: float, continuous: bool) -> None:
        """Another stream of the same unit: it kept counting while the host was not listening,
        so the step into the next read spans a time only its receive time can tell."""
        self.interval_s, self.continuous = float(interval_s), bool(continuous)
        self.off_last = None
        self._resume = True

    def predict(self, ext) -> np.ndarray | None:
        """Sample times of extended counters by the running lower envelope of the receive
        times (emission plus the least latency seen in the last minute); None until the tick
        and a floor are known."""
        if self.tick_s is None or not self._floor:
            return None
        return self._floor_offset() + self.tick_s * np.asarray(ext, float)

    # -- the public step -------------------------------------------------------------------
    def extend(self, counter, t_rx_s: float | None = None, offsets=None) -> tuple[np.ndarray, int]:
        """(extended counter of every sample of this read, the read's flag). t_rx_s None (a
        capture without host times): bytes and nominal rate alone."""
        raw = np.asarray(counter).astype(np.int64) % self.rollover
        k = raw.size
        if k == 0:
            return raw, FLAG_OK
        m = self._intervals(raw, offsets)
        steps = np.diff(raw) % self.rollover
        if self.tick_s is None and self.continuous:
            self._learn_steps.extend(int(s) for s in steps[(m[1:] == 1) & (steps > 0)])
            if len(self._learn_steps) >= _LEARN_STEPS:
                self.tick_s = self.interval_s / float(np.mean(self._learn_steps))
                self.tick_learnt_from_bytes = True
        flag = FLAG_OK
        inner = steps + self.rollover * self._inner_wraps(steps, m[1:])
        wrap = self._wrap_s()
        if k > 1 and wrap is not None and wrap <= self.interval_s:
            flag = FLAG_AMBIGUOUS          # a wrap within one interval: the nominal rate alone
        if self.c_last is None:
            ext = raw[0] + np.concatenate(([0], np.cumsum(inner)))
        else:
            s1 = int((raw[0] - self.c_last) % self.rollover)
            n1, f1 = self._first_wraps(s1, int(m[0]), int(inner.sum()), t_rx_s)
            flag = max(flag, f1)
            head = self.c_last + s1 + self.rollover * n1
            ext = head + np.concatenate(([0], np.cumsum(inner)))
        if self.tick_s is None and not self.continuous:
            self._learn_polled(int(ext[-1]), t_rx_s)
        self._count_lost(ext)
        self.stats.reads += 1
        self.stats.ambiguous_reads += flag == FLAG_AMBIGUOUS
        self.stats.conflict_reads += flag == FLAG_CONFLICT
        self.c_last = int(ext[-1])
        self._resume = False
        if offsets is not None and len(offsets):
            self.off_last = int(np.asarray(offsets)[-1])
        if t_rx_s is not None and math.isfinite(t_rx_s):
            self.t_last_rx = float(t_rx_s)
            self._note_floor(self.c_last, self.t_last_rx)
        return ext, flag

    # -- evidence ----------------------------------------------------------------------------
    def _intervals(self, raw: np.ndarray, offsets) -> np.ndarray:
        """Stream intervals before each sample (the first: since the previous read's last) as
        the byte gaps count them; 1 where bytes cannot tell."""
        m = np.ones(raw.size, np.int64)
        if not self.continuous or offsets is None:
            return m
        off = np.asarray(offsets, np.int64)
        if off.size != raw.size:
            return m
        if self.off_last is not None and off[0] <= self.off_last:
            self._resume = True               # a new stream: its offsets start again
        prev = self.off_last if self.off_last is not None and not self._resume \
            else off[0] - PACKET_LEN
        gaps = np.diff(np.concatenate(([prev], off)))
        return np.maximum(1, np.rint(gaps / PACKET_LEN).astype(np.int64))

    def _wrap_s(self) -> float | None:
        return None if self.tick_s is None else self.rollover * self.tick_s

    def _inner_wraps(self, steps: np.ndarray, m: np.ndarray) -> np.ndarray:
        """Whole wraps in each step inside a read: the count that puts the step nearest m
        nominal intervals (the receive times say nothing inside one read)."""
        if steps.size == 0 or self.tick_s is None:
            return np.zeros(steps.size, np.int64)
        nominal = m * (self.interval_s / self.tick_s)
        return np.maximum(0, np.rint((nominal - steps) / self.rollover)).astype(np.int64)

    def _first_wraps(self, s1: int, m1: int, inner_ticks: int, t_rx_s) -> tuple[int, int]:
        """Whole wraps in the step from the previous read's last sample into this read."""
        if self.tick_s is None:
            return 0, FLAG_OK
        tick, roll = self.tick_s, self.rollover
        n_nom = max(0, int(round((m1 * self.interval_s / tick - s1) / roll)))
        if t_rx_s is None or not math.isfinite(t_rx_s) or not self._floor or self.c_last is None:
            return n_nom, FLAG_OK
        # u: the seconds from the previous read's last sample to this read, its own latency
        # above the floor included; this read's last sample lies between u - L and u (a little
        # more, for a floor not yet seen at its least)
        floor_a = self._floor_offset()
        u = t_rx_s - floor_a - tick * self.c_last
        young = len(self._floor) < 8          # the floor is not yet seen at its least
        slack = self.latency_max_s if young else max(0.25 * self.latency_max_s, 0.005)
        lo_s, hi_s = u - self.latency_max_s, u + slack
        base = s1 + inner_ticks
        n_lo = max(0, math.ceil((lo_s / tick - base) / roll))
        n_hi = math.floor((hi_s / tick - base) / roll)
        if self._resume and n_lo <= n_hi:    # a pause: the least latency is the best guess
            return n_hi, (FLAG_AMBIGUOUS if n_hi > n_lo else FLAG_OK)
        if n_lo <= n_nom <= n_hi:
            return n_nom, (FLAG_AMBIGUOUS if n_hi > n_lo else FLAG_OK)
        if n_lo <= n_hi:                      # the times say otherwise: they win
            return (n_lo if n_nom < n_lo else n_hi), FLAG_CONFLICT
        return n_nom, FLAG_CONFLICT           # no count fits (a wrap longer than the window)

    def _count_lost(self, ext: np.ndarray) -> None:
        if self.tick_s is None or self.c_last is None:
            return
        spanned = round((int(ext[-1]) - self.c_last) * self.tick_s / self.interval_s)
        self.stats.lost_intervals += max(0, spanned - ext.size)
        d = np.diff(np.concatenate(([self.c_last], ext))) * (self.tick_s / self.interval_s)
        self.stats.steps += d.size
        if self.continuous:       # whole intervals: the byte count says how many
            off = (np.abs(d - np.rint(d)) > 0.25) | (np.rint(d) < 1)
        else:                     # a poll's sample is the unit's latest: within half a poll
            off = np.abs(d - 1.0) > 0.5
        self.stats.off_nominal_steps += int(np.count_nonzero(off))

    # -- the latency floor -------------------------------------------------------------------
    def _note_floor(self, c: int, t: float) -> None:
        """One (counter, receive time) per half second, the least-latency read of it, over the
        last minute; the floor is their least latency."""
        b = int(t // _FLOOR_BIN_S)
        q = self._floor
        tick = self.tick_s or 0.0
        if q and q[-1][0] == b:
            _, c0, t0 = q[-1]
            if t - tick * c < t0 - tick * c0:
                q[-1] = (b, c, t)
                if self._floor_tick == self.tick_s:
                    self._floor_a = min(self._floor_a, t - tick * c)
            return
        q.append((b, c, t))
        while (b - q[0][0]) * _FLOOR_BIN_S > _FLOOR_MEMORY_S:
            q.popleft()
        if self.tick_s is not None and not self.continuous and len(q) >= 16 and len(q) % 16 == 0:
            self._refine_tick()
        self._floor_tick = None               # recomputed when next asked

    def _floor_offset(self) -> float:
        """offset a of the least-latency line t = a + tick * c over the last minute."""
        if self._floor_tick != self.tick_s:
            c = np.array([x[1] for x in self._floor], float)
            t = np.array([x[2] for x in self._floor], float)
            self._floor_a = float(np.min(t - self.tick_s * c))
            self._floor_tick = self.tick_s
        return self._floor_a

    def _refine_tick(self) -> None:
        """A polled stream's tick (first learnt from 2 s of receive times, ~1 % off) from the
        lower envelope of the least-latency reads of the last minute. (A continuous stream's,
        from the byte count, is already far better than receive times can give.)"""
        c = np.array([x[1] for x in self._floor], float)
        t = np.array([x[2] for x in self._floor], float)
        if np.ptp(t) < 5.0 or np.ptp(c) <= 0:
            return
        tick = lower_hull_line(c - c[0], t)[1]
        if self.tick_s is not None and tick > 0 and abs(tick / self.tick_s - 1.0) < 0.05:
            self.tick_s = tick

    # -- learning the tick -------------------------------------------------------------------
    def _learn_polled(self, c_last: int, t_rx_s) -> None:
        """The first polls, each step taken as under one wrap: the tick is elapsed time over
        counts once they span 2 s. A counter that wraps within two polls breaks that
        assumption (docs/imu400.md): such a unit needs its counter_tick_s."""
        if t_rx_s is None or not math.isfinite(t_rx_s):
            return
        self._learn_t.append((c_last, float(t_rx_s)))
        (c0, t0), (c1, t1) = self._learn_t[0], self._learn_t[-1]
        if len(self._learn_t) >= 8 and t1 - t0 >= 2.0 and c1 > c0:
            self.tick_s = (t1 - t0) / (c1 - c0)
            if self.rollover * self.tick_s < 2.0 * self.interval_s:
                self.note = ("the counter wraps within two polls: its tick cannot be learnt "
                             "from polled samples; give the unit's counter_tick_s")


# ----------------------------------------------------------------------------- the clock's fit

@dataclass(frozen=True)
class EnvelopeFit:
    """t = offset_s + tick_s * counter under the receive times, and whether to trust it."""

    tick_s: float
    offset_s: float
    n: int
    early: int                       # reads before the line (left out of the fit)
    latency_median_s: float          # receive time above the line: the typical read latency
    latency_p95_s: float
    worst_stretch_s: float           # the largest least-latency of a stretch of the record
    uncertainty_s: float             # how closely the reads pin the line (see the fit)
    accepted: bool
    reason: str

    def to_dict(self) -> dict:
        return {"tick_s": self.tick_s, "offset_s": self.offset_s, "n": self.n,
                "early_reads": self.early, "latency_median_s": self.latency_median_s,
                "latency_p95_s": self.latency_p95_s, "worst_stretch_s": self.worst_stretch_s,
                "uncertainty_s": self.uncertainty_s, "residual_rms_s": self.latency_median_s,
                "applied_to_t_s": self.accepted, "refused": None if self.accepted else self.reason}


def lower_hull_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of the line y = a + b x under every point that is highest at the points' mean x:
    the edge of their lower convex hull above that mean (the least-sum-of-gaps line)."""
    order = np.argsort(x, kind="stable")
    xs, ys = x[order], y[order]
    hull: list[int] = []
    for i in range(xs.size):                 # Andrew's monotone chain, lower half
        while len(hull) >= 2:
            i0, i1 = hull[-2], hull[-1]
            if (xs[i1] - xs[i0]) * (ys[i] - ys[i0]) - (ys[i1] - ys[i0]) * (xs[i] - xs[i0]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    xm = float(x.mean())
    hx = xs[hull]
    j = int(np.clip(np.searchsorted(hx, xm), 1, len(hull) - 1))
    i0, i1 = hull[j - 1], hull[j]
    if xs[i1] == xs[i0]:
        return float(ys[i0]), 0.0
    b = float((ys[i1] - ys[i0]) / (xs[i1] - xs[i0]))
    return float(ys[i0] - b * xs[i0]), b


def fit_clock_envelope(counter, t_rx_s, latency_max_s: float = READ_LATENCY_MAX_S,
                       stretches: int | None = None, nominal_tick_s: float | None = None,
                       tick_tolerance: float = TICK_TOLERANCE) -> EnvelopeFit:
    """The unit's clock under the receive times of the least-latency reads.

    A robust line first (fit_clock_model: bisquare weights leave late reads out) finds the reads
    that came *before* it by more than its scale allows: impossible for a right counter (a read
    never precedes its sample), they are a miscounted wrap or a restarted unit, and at most 1 %
    of them are left out. Then the lower hull of the rest gives the line: of the lines under
    every read, the one highest at their mean (the maximum-likelihood line for a one-sided
    latency). Refused when: fewer than 10 reads; a tick <= 0, or one more than
    tick_tolerance off nominal_tick_s (the tick the byte count and the nominal rate give); too
    many early reads; or a stretch of the record (`stretches`, default one per 200 reads, 2 to
    32) whose least-latency read lies more than latency_max_s above the line: latency cannot
    explain that, a miscounted counter can. uncertainty_s: the median over the stretches of
    their least-latency read's height above the line, how closely the reads pin it; the
    sample times' error, beyond the latency floor no receive time shows, is of that order."""
    c = np.asarray(counter, float).reshape(-1)
    t = np.asarray(t_rx_s, float).reshape(-1)
    n = c.size
    nan = math.nan
    if n < 2 or np.ptp(c) == 0:
        return EnvelopeFit(nan, nan, n, 0, nan, nan, nan, nan, False,
                           f"{n} reads with distinct counters: too few for a clock")
    c0 = float(c[0])
    x = c - c0
    robust = fit_clock_model(x, t)
    r = t - (robust.offset_s + robust.tick_s * x)
    scale = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-4)
    early = r < np.quantile(r, 0.5) - 6.0 * scale - 1e-3
    keep = ~early
    a, b = lower_hull_line(x[keep], t[keep]) if keep.sum() >= 2 else (robust.offset_s,
                                                                      robust.tick_s)
    if stretches is None:
        stretches = int(np.clip(n // 200, 2, 32))
    edges = np.linspace(t.min(), t.max(), stretches + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, stretches - 1)
    lat = t - (a + b * x)
    least = np.array([lat[keep & (which == s)].min() for s in range(stretches)
                      if np.any(keep & (which == s))])
    worst = float(least.max()) if least.size else nan
    unc = float(np.median(least)) if least.size else nan
    med, p95 = float(np.median(lat[keep])), float(np.quantile(lat[keep], 0.95))
    offset = a - b * c0
    reason = ""
    if n < 10:
        reason = f"{n} reads: too few for a clock"
    elif not b > 0:
        reason = f"fitted tick {b:.3g} s is not positive"
    elif nominal_tick_s and abs(b / nominal_tick_s - 1.0) > tick_tolerance:
        reason = (f"the fitted tick {b:.6g} s is {100 * (b / nominal_tick_s - 1):+.2f} % off the "
                  f"{nominal_tick_s:.6g} s the byte count and the nominal rate give: the "
                  "counter was miscounted or the unit restarted")
    elif early.sum() > _EARLY_FRACTION_MAX * n:
        reason = (f"{int(early.sum())} of {n} reads arrive before the fitted clock says their "
                  "samples were sent: the counter was miscounted or the unit restarted")
    elif worst > latency_max_s:
        reason = (f"a stretch of the record has no read within {1e3 * worst:.0f} ms of the "
                  f"fitted clock, more than the {1e3 * latency_max_s:.0f} ms read latency "
                  "can explain: the counter was miscounted (a wrap) or the unit's clock jumped")
    return EnvelopeFit(float(b), float(offset), n, int(early.sum()), med, p95, worst, unc,
                       not reason, reason)
