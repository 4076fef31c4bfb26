"""A polled IMU400CD's sample times from when each `G` was sent, not from when its reply came.

The host knows when it sent each `G`; the unit answers it with a sample taken a response delay
after it arrived (the units entry's `poll_delay_s`; undocumented, so by default the newest of
the unit's 133 Hz samples: -3.8 ms +- 2.2 ms). A reply's receive time adds whatever the line,
an adapter and a busy host add, and no receive time can show the least of that; the send
instant does not carry it. So a polled sample's host time is its G's send instant plus the
delay, and the clock model is fitted through those (`fit_clock_sends`).

Which G a reply answers (`PollMatcher`): the byte count first (every G draws one 18-byte reply,
so a reply later than a poll period, or a corrupted one, still counts as its own), checked by the
unit's counter: a reply whose counter puts it a poll away from the G the bytes give is marked and
left unstamped; when several replies in a row agree on another G (a G whose reply never came, or
bytes that were not the unit's), the counter's G is taken from then on.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from labkit.instruments.imu400_codec import PACKET_LEN, fit_clock_model
from labkit.instruments.protocols import PollSends

CHECK_REPLIES = 16          # matched replies whose counters predict the next reply's G
CHECK_MIN = 8               # ..needed before the counter checks the bytes at all
RESYNC_REPLIES = 3          # replies in a row on another G before the counter overrules the bytes
RESYNC_SPAN = 4             # ..at most this many G's from the one the bytes give
_EARLY_FRACTION_MAX = 0.01  # replies allowed to arrive before the line (clock noise)
PAIRS_MAX = 1 << 16         # pairs kept for the fit; then every other one (uniform in time)


@dataclass
class PollStats:
    sent: int = 0               # G's sent
    matched: int = 0            # replies stamped from their G
    late: int = 0               # ..of which received after the next G had gone out
    marked: int = 0             # replies not stamped from a G: their counter disagreed
    unanswered: int = 0         # G's that no reply was matched to, before the last matched one
    resyncs: int = 0            # times the counter overruled the byte count

    def to_dict(self) -> dict:
        return {"sent": self.sent, "matched": self.matched, "late": self.late,
                "marked": self.marked, "unanswered": self.unanswered, "resyncs": self.resyncs}


class _Sends:
    """Send instants of G 0, 1, ... of a stream, indexed by G number; the ones no reply can
    answer any more (well before the last stamped) are let go, so memory stays flat."""

    KEEP = 1024

    def __init__(self):
        self._t: list[float] = []
        self.base = 0                                # G number of _t[0]

    def __len__(self) -> int:
        return self.base + len(self._t)

    def __getitem__(self, g: int) -> float:
        i = g - self.base
        return self._t[i] if 0 <= i < len(self._t) else math.nan

    def extend(self, t) -> None:
        self._t.extend(float(x) for x in t)

    def forget_before(self, g: int) -> None:
        drop = g - self.KEEP - self.base
        if drop > self.KEEP:
            del self._t[:drop]
            self.base += drop


@dataclass
class _Stream:
    number: int
    sent: _Sends = field(default_factory=_Sends)
    ends: deque = field(default_factory=lambda: deque(maxlen=16))   # (stream bytes, read time)
    g_last: int = -1                             # the G the last reply answered (or bytes gave)
    g_stamped: int = -1                          # the last G a reply was stamped from
    off_last: int | None = None                  # that reply's byte offset in the stream


class PollMatcher:
    """The G each polled reply answers, read by read (see the module's docstring)."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self.stats = PollStats()
        self.delay: tuple[float, float, str] | None = None   # the driver's (delay, sigma, source)
        self._s: _Stream | None = None
        self._recent: deque = deque(maxlen=CHECK_REPLIES)    # (counter, send instant) matched
        self._pending = (0, 0)                               # (G shift, replies in a row)
        self._writes: list[float] = []                       # write durations seen (a sample)

    def add(self, polls: PollSends, period_s: float | None = None,
            stream_bytes: int | None = None, t_rx_s: float | None = None) -> None:
        """The G's a read brought word of (the driver's PollSends), and the read itself (the
        stream's bytes at its end, its time), samples or not."""
        if period_s is not None:
            self.period_s = float(period_s)
        if self._s is None or polls.stream != self._s.number:
            self._s = _Stream(polls.stream)          # a new stream: G's and bytes count afresh
            self._recent.clear()
            self._pending = (0, 0)
        s = self._s
        if polls.first != len(s.sent):               # a read handed on twice or out of order
            raise ValueError(f"poll log: G {polls.first} follows G {len(s.sent) - 1}")
        s.sent.extend(polls.sent_s)
        self.stats.sent += len(polls.sent_s)
        w = np.asarray(polls.write_s, float)
        if len(self._writes) < 4096:
            self._writes.extend(float(x) for x in w[np.isfinite(w)][:64])
        self.delay = (polls.delay_s, polls.delay_sigma_s, polls.delay_source)
        if stream_bytes is not None and t_rx_s is not None:
            s.ends.append((int(stream_bytes), float(t_rx_s)))

    def arrivals(self, offsets, t_rx_s: float) -> np.ndarray:
        """When each packet's last byte was read: the first recent read that reached it. The
        framing may keep a polled packet back until the next reply, so the read that decoded
        it can come a poll after its bytes."""
        n = 0 if offsets is None else len(offsets)
        ends = self._s.ends if self._s is not None else ()
        if not n or not ends:
            return np.full(n, float(t_rx_s))
        e = np.array([x for x, _ in ends], float)
        t = np.array([x for _, x in ends], float)
        i = np.searchsorted(e, np.asarray(offsets, float) + PACKET_LEN, side="left")
        return np.where(i < e.size, t[np.minimum(i, e.size - 1)], float(t_rx_s))

    @property
    def write_median_s(self) -> float:
        return float(np.median(self._writes)) if self._writes else 0.0

    def match(self, offsets, counter_ext, tick_s: float | None,
              t_rx_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(each reply's G send instant on the run clock, whether it is its own G's, when its
        bytes were read): a marked reply gets the send instant its counter predicts from the
        recent replies', or NaN when there is no prediction yet."""
        c = np.asarray(counter_ext, np.int64)
        out = np.full(c.size, np.nan)
        own = np.zeros(c.size, bool)
        s = self._s
        arrived = self.arrivals(offsets, t_rx_s)
        if arrived.size != c.size:
            arrived = np.full(c.size, float(t_rx_s))
        if s is None:
            self.stats.marked += c.size
            return out, own, arrived
        for i in range(c.size):
            o = None if offsets is None or len(offsets) != c.size else int(offsets[i])
            if o is None:
                g = s.g_last + 1
            elif s.off_last is None:
                g = max(s.g_last + 1, int(round(o / PACKET_LEN)))
            else:
                g = s.g_last + max(1, int(round((o - s.off_last) / PACKET_LEN)))
            g, stamped, predicted = self._check(g, int(c[i]), tick_s, float(arrived[i]))
            if g > s.g_last + 1 and s.g_last >= 0:
                self.stats.unanswered += g - s.g_last - 1
            s.g_last, s.off_last = g, o
            if stamped:
                s.g_stamped = g
                s.sent.forget_before(g)
                out[i], own[i] = s.sent[g], True
                self._recent.append((int(c[i]), s.sent[g]))
                self.stats.matched += 1
                self.stats.late += int(g + 1 < len(s.sent) and arrived[i] > s.sent[g + 1])
            else:
                out[i] = predicted
                self.stats.marked += 1
        return out, own, arrived

    def _check(self, g: int, c: int, tick_s: float | None,
               t_rx_s: float) -> tuple[int, bool, float]:
        """(the G, whether to stamp from it, the send instant the counter predicts): the byte
        count's G unless the counter says the reply answers another; several replies in a row
        on the same other G move the count."""
        st = self._s
        assert st is not None                     # match() has a stream to check against
        sent = st.sent
        if not tick_s or len(self._recent) < CHECK_MIN:
            return g, math.isfinite(sent[g]), math.nan
        # the send instant the recent replies' counters predict for this one
        predicted = float(np.median([s_j + tick_s * (c - c_j) for c_j, s_j in self._recent]))
        tol = 0.5 * self.period_s
        known = math.isfinite(sent[g])
        if known and abs(sent[g] - predicted) <= tol:
            self._pending = (0, 0)
            return g, True, predicted
        # a reply answers a G after the last stamped one, sent before its bytes came
        lo = max(st.g_stamped + 1, g - RESYNC_SPAN)
        cand = [j for j in range(lo, min(len(sent), g + RESYNC_SPAN + 1)) if sent[j] <= t_rx_s]
        best = min(cand, key=lambda j: abs(sent[j] - predicted)) if cand else g
        if best == g or abs(sent[best] - predicted) > 0.5 * tol:
            self._pending = (0, 0)                 # a reply out of step (a unit slow to answer)
            return g, False, predicted
        shift = best - g
        n = self._pending[1] + 1 if self._pending[0] == shift else 1
        self._pending = (shift, n)
        if n < RESYNC_REPLIES:
            return g, False, predicted
        self._pending = (0, 0)
        self.stats.resyncs += 1
        return best, True, predicted


class SendPairs:
    """(extended counter, send instant + delay, receive time) of the stamped replies, for the fit.
    Memory is fixed: when full, every other pair is dropped and from then on every other one
    kept, so the pairs stay spread evenly over the record."""

    def __init__(self, capacity: int = PAIRS_MAX):
        self._a = np.zeros((capacity, 3))
        self.n = 0
        self._stride, self._seen = 1, 0

    def add(self, counter_ext, t_s, t_rx_s) -> None:
        for c, t, r in zip(np.asarray(counter_ext, float), np.asarray(t_s, float),
                           np.asarray(t_rx_s, float) * np.ones(np.size(t_s))):
            if self._seen % self._stride == 0:
                if self.n == len(self._a):
                    half = self._a[:self.n:2].copy()
                    self.n = len(half)
                    self._a[:self.n] = half
                    self._stride *= 2
                self._a[self.n] = (c, t, r)
                self.n += 1
            self._seen += 1

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self._a[:self.n]
        return a[:, 0], a[:, 1], a[:, 2]


@dataclass(frozen=True)
class SendFit:
    """t = offset_s + tick_s * counter through the G send instants plus the response delay."""

    tick_s: float
    offset_s: float
    n: int
    scatter_s: float              # robust scale of the pairs about the line (the sample's age)
    fit_sigma_s: float            # how well the pairs pin the line (scatter / sqrt(n))
    early: int                    # replies received before the line says their sample was taken
    latency_median_s: float       # receive time above the line: the reply's latency
    latency_p95_s: float
    worst_stretch_s: float        # the largest |median residual| of a stretch of the record
    steps_off: int                # counter steps that disagree with their G's send spacing
    uncertainty_s: float          # 1 sigma of the sample times: delay, fit and send stamp
    accepted: bool
    reason: str


def fit_clock_sends(counter, t_s, t_rx_s, *, period_s: float, delay_sigma_s: float,
                    write_s: float = 0.0, stretches: int | None = None) -> SendFit:
    """The unit's clock through (counter, G send instant + delay): a robust line (the delay's
    spread is symmetric about its mean, a reply slow to come has zero weight). Refused when:
    fewer than 10 pairs; a tick <= 0; more than 5 % of the counter's steps between consecutive
    pairs off their send spacing by more than half a poll (a counter that wraps faster than its
    tick could be learnt, or that is no time counter: the polls' own cadence, which a busy host
    does not keep, is not the measure); more than 1 % of the replies received before the line
    (the delay is set too late, or replies were put on the wrong G); or a stretch of the record
    (one per 200 pairs, 2 to 32) whose median lies off the line by more than a quarter poll and
    4 delay sigmas (replies put on another G, or the unit's clock jumped). uncertainty_s: the
    delay's sigma, the fit's and the median write's time, in quadrature."""
    c = np.asarray(counter, float).reshape(-1)
    t = np.asarray(t_s, float).reshape(-1)
    r = np.asarray(t_rx_s, float).reshape(-1)
    n, nan = c.size, math.nan
    if n < 2 or np.ptp(c) == 0:
        return SendFit(nan, nan, n, nan, nan, 0, nan, nan, nan, 0, nan, False,
                       f"{n} stamped replies with distinct counters: too few for a clock")
    m = fit_clock_model(c - c[0], t)
    tick, offset = m.tick_s, m.offset_s - m.tick_s * c[0]
    line = offset + tick * c
    res = t - line
    scatter = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-9)
    inlier = np.abs(res) <= 4.685 * scatter
    fit_sigma = scatter / math.sqrt(max(int(inlier.sum()), 1))
    lat = r - line
    early = int(np.count_nonzero(lat < -max(write_s, 1e-4)))
    if stretches is None:
        stretches = int(np.clip(n // 200, 2, 32))
    edges = np.linspace(t.min(), t.max(), stretches + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, stretches - 1)
    meds = [float(np.median(res[which == k])) for k in range(stretches) if np.any(which == k)]
    worst = max((abs(x) for x in meds), default=nan)
    steps_off = int(np.count_nonzero(np.abs(tick * np.diff(c) - np.diff(t)) > 0.5 * period_s))
    unc = math.sqrt(delay_sigma_s ** 2 + fit_sigma ** 2 + write_s ** 2)
    bound = max(0.25 * period_s, 4.0 * delay_sigma_s)
    reason = ""
    if n < 10:
        reason = f"{n} stamped replies: too few for a clock"
    elif not tick > 0:
        reason = f"fitted tick {tick:.3g} s is not positive"
    elif steps_off > 0.05 * (n - 1):
        reason = (f"{steps_off} of {n - 1} counter steps disagree with their G's send instants "
                  "by more than half a poll: the counter wraps faster than its tick could be "
                  "learnt (give the unit's counter_tick_s) or it is not a time counter")
    elif early > _EARLY_FRACTION_MAX * n:
        reason = (f"{early} of {n} replies arrive before the fitted clock says their samples were "
                  "taken: the unit's poll_delay_s is set too late, or replies were put on the "
                  "wrong G")
    elif worst > bound:
        reason = (f"a stretch of the record lies {1e3 * worst:.1f} ms off the fitted clock, more "
                  f"than the {1e3 * bound:.1f} ms the response delay allows: replies were put on "
                  "another G, or the unit's clock jumped")
    return SendFit(float(tick), float(offset), n, scatter, fit_sigma, early,
                   float(np.median(lat)), float(np.quantile(lat, 0.95)), worst, steps_off, unc,
                   not reason, reason)


BASIS = "poll send time + the unit's response delay"


def clock_model_from_polls(matcher: PollMatcher, pairs: SendPairs) -> dict | None:
    """The session's clock model (docs/session-format.md) from the stamped replies, or None
    when no reply was stamped (a continuous record: the receive times' envelope decides)."""
    if pairs.n == 0 or matcher.delay is None:
        return None
    d, sd, source = matcher.delay
    c, t, r = pairs.arrays
    w = matcher.write_median_s
    fit = fit_clock_sends(c, t, r, period_s=matcher.period_s, delay_sigma_s=sd, write_s=w)
    return {"tick_s": fit.tick_s, "offset_s": fit.offset_s, "n": fit.n, "basis": BASIS,
            "method": "poll send time", "response_delay_s": d, "response_delay_sigma_s": sd,
            "response_delay_source": source, "send_write_median_s": w,
            "scatter_s": fit.scatter_s, "residual_rms_s": fit.scatter_s,
            "fit_sigma_s": fit.fit_sigma_s, "uncertainty_s": fit.uncertainty_s,
            "uncertainty_kind": "1 sigma: response delay, fit and send stamp in quadrature",
            "early_reads": fit.early, "latency_median_s": fit.latency_median_s,
            "latency_p95_s": fit.latency_p95_s, "worst_stretch_s": fit.worst_stretch_s,
            "counter_steps_off": fit.steps_off,
            "polls": matcher.stats.to_dict(), "applied_to_t_s": fit.accepted,
            "refused": None if fit.accepted else fit.reason}
