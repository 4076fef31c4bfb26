"""Acquisition: the IMU stream and the table telemetry into the session, off the engine's thread.

The IMU driver's reader hands each chunk to `ImuAcquisition`, which only queues it (a bounded
queue: the serial reader never waits on the disk); one recorder thread writes the raw bytes and
samples, extends the unit's 16-bit counter, counts timing faults and keeps what the clock model
needs. At the end the recorder fits the clock model from what it holds; nothing written is read
back or rewritten. `TablePoller` reads position, rate and interlocks at a fixed cadence of clock
time and watches for faults.
"""
from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from labkit.core.angles import wrap_deg
from labkit.core.clock import next_on_grid, wake_event
from labkit.instruments.imu400_codec import extend_counter, fit_clock_model
from labkit.instruments.protocols import ImuChunk
from labkit.procedure.memtrace import MemoryTrace

QUEUE_CHUNKS = 4096          # ~30 s of 133 Hz stream in typical reads; a full queue blocks the reader
COUNTER_WRAP = 1 << 16
CLOCK_BIN_S = 0.5            # one (counter, receive time) pair kept per bin: the earliest-arriving
CLOCK_PAIRS_MAX = 1 << 16    # 9 h of 0.5 s bins (1 MB); then bins merge to 1 s, 2 s, ...


class SampleMark:
    """The index of the first sample at or after t_s, known once such a sample has arrived."""

    def __init__(self, t_s: float, wake: threading.Event):
        self.t_s, self.done = t_s, wake
        self.index: int | None = None


@dataclass
class TimingQuality:
    """Sample-time faults found while recording (sample times from the unit's counter)."""

    samples: int = 0
    backward: int = 0                 # a counter that went back
    duplicates: int = 0               # the same sample twice (a polled unit asked twice quickly)
    gaps: int = 0                     # an interval over 1.5 nominal periods (lost samples)
    longest_interval_s: float = 0.0

    @property
    def faults(self) -> int:
        return self.backward + self.duplicates + self.gaps

    def to_dict(self) -> dict:
        return {"samples": self.samples, "backward": self.backward, "duplicates": self.duplicates,
                "gaps": self.gaps, "longest_interval_s": self.longest_interval_s,
                "faults": self.faults}


class ClockPairs:
    """(extended counter, receive time) of the last sample of each read, one pair per bin: the
    read whose receive time lies closest to the emission (least latency) wins its bin.

    Memory is fixed: when `capacity` pairs are held the bins double (the least-latency pair of
    each wider bin is kept), so a day holds as many pairs as nine hours."""

    def __init__(self, capacity: int = CLOCK_PAIRS_MAX, bin_s: float = CLOCK_BIN_S):
        self._c = np.zeros(capacity, np.int64)
        self._t = np.zeros(capacity)
        self.n = 0
        self.bin_s = bin_s
        self.tick_s: float | None = None       # coarse tick, known after a few seconds
        self._bin: int | None = None
        self._head = 0                          # pairs taken before the tick was known

    @property
    def counter(self) -> np.ndarray:
        return self._c[:self.n]

    @property
    def t_rx_s(self) -> np.ndarray:
        return self._t[:self.n]

    def _push(self, c: int, t_rx_s: float) -> None:
        if self.n == len(self._c):
            self._merge()
        self._c[self.n], self._t[self.n] = c, t_rx_s
        self.n += 1
        if self.tick_s is not None and self.n >= 32 and self.n & (self.n - 1) == 0:
            self._refine_tick()

    def _refine_tick(self) -> None:
        """The tick from every pair held. The first estimate (a few seconds of reads) is off by
        ~1e-3, which across one bin of a long record (1e5 ticks) is more than the latency that
        decides which read the bin keeps."""
        c = self._c[self._head:self.n].astype(float)
        if len(c) >= 2 and np.ptp(c) > 0:
            tick = float(np.polyfit(c - c[0], self._t[self._head:self.n], 1)[0])
            if tick > 0:
                self.tick_s = tick

    def _merge(self) -> None:
        """Bins twice as wide: of the pairs in each, the least-latency one is kept."""
        h, n = self._head, self.n
        if n - h < 2:                                       # a tiny capacity: merge the head too
            h = self._head = 0
        self._refine_tick()
        width = 2.0 * self.bin_s
        while True:
            c, t = self._c[h:n], self._t[h:n]
            b = np.floor(t / width).astype(np.int64)
            if len(np.unique(b)) < n - h:
                break
            width *= 2.0                                    # sparse reads: one pair per bin already
        lat = t - (self.tick_s or 0.0) * c                  # receive time less emission, + const
        order = np.lexsort((lat, b))
        first = np.concatenate([[True], b[order][1:] != b[order][:-1]])
        keep = np.sort(order[first])
        m = len(keep)
        self._c[h:h + m], self._t[h:h + m] = c[keep], t[keep]
        self.n = h + m
        self.bin_s = width
        self._bin = int(self._t[self.n - 1] // self.bin_s)

    def add(self, c: int, t_rx_s: float) -> None:
        if self.tick_s is None:
            self._push(c, t_rx_s)
            self._head = self.n
            c0, t0 = int(self._c[0]), float(self._t[0])
            if self.n >= 8 and t_rx_s - t0 >= 2.0 and c > c0:
                self.tick_s = (t_rx_s - t0) / (c - c0)
            return
        b = int(t_rx_s // self.bin_s)
        if b != self._bin:
            self._bin = b
            self._push(c, t_rx_s)
        else:
            i = self.n - 1
            if t_rx_s - self.tick_s * c < self._t[i] - self.tick_s * self._c[i]:
                self._c[i], self._t[i] = c, t_rx_s

    def fit(self) -> dict | None:
        c, t = self.counter.astype(float), self.t_rx_s.copy()
        if len(c) < 2 or np.ptp(c) == 0:
            return None
        model = fit_clock_model(c, t).to_dict()
        model["basis"] = f"host receive time, earliest read per {self.bin_s:g} s"
        t_model = model["offset_s"] + model["tick_s"] * c
        dev = float(np.median(np.abs(t_model - t)))
        # Sample times from the unit's own counter are exact in spacing; receive times carry
        # read latency and bursts. Use the counter unless the fit is implausible (a restarted
        # unit, a tick of the wrong sign).
        model["applied_to_t_s"] = bool(len(c) >= 10 and model["tick_s"] > 0 and dev < 0.25)
        return model


class ImuAcquisition:
    """Callable handed to the IMU driver's stream; records on its own thread."""

    def __init__(self, writer, clock, t0_s: float, nominal_rate_hz: float, stats=None,
                 queue_chunks: int = QUEUE_CHUNKS, on_error=None):
        self.writer, self.clock, self.t0_s = writer, clock, t0_s
        self.on_error = on_error            # called (from the recorder thread) on a failure
        self.stats = stats                  # the driver's live counters, so a crash keeps them too
        self.dt_s = 1.0 / nominal_rate_hz
        self.error: BaseException | None = None
        self.timing = TimingQuality()
        self.n_samples = 0
        self.last_temp_c = math.nan
        self.last_t_s: float | None = None
        self.queue_high_water = 0
        self.memory = MemoryTrace()
        self._q: queue.Queue = queue.Queue(maxsize=queue_chunks)
        self._item = wake_event(clock)
        self._lock = threading.Lock()
        self._marks: list[SampleMark] = []
        self._last_t_host: np.ndarray = np.empty(0)   # host times of the last read's samples
        self._pairs = ClockPairs()
        self._c_ext: int | None = None      # extended counter of the last sample
        self._t_last_rx: float | None = None
        self._stopping = False
        self._part = clock.participant("imu-recorder")
        self._thread = threading.Thread(target=self._run, name="imu-recorder", daemon=True)
        self._thread.start()

    def set_nominal_rate(self, rate_hz: float) -> None:
        self.dt_s = 1.0 / rate_hz

    # -- the driver's side --------------------------------------------------------------------
    def __call__(self, chunk: ImuChunk) -> None:
        if self.error is not None:
            raise RuntimeError(f"recording failed: {self.error}")
        self._q.put(chunk)
        self.queue_high_water = max(self.queue_high_water, self._q.qsize())
        self._item.set()

    # -- marks (segment boundaries by sample time) -------------------------------------------
    def mark(self, t_s: float) -> SampleMark:
        m = SampleMark(t_s, wake_event(self.clock))
        with self._lock:
            if self.last_t_s is not None and self.last_t_s >= t_s:
                # Already past (a late mark): the first sample at or after t_s, as a mark in
                # time would have placed it, as far as the last read's samples tell.
                last = self._last_t_host
                m.index = self.n_samples - (len(last) - int(np.searchsorted(last, t_s)))
                m.done.set()
            else:
                self._marks.append(m)
        return m

    def resolve(self, mark: SampleMark) -> int:
        """The mark's index; if no sample reached it (the stream ended), every sample so far."""
        with self._lock:
            if mark.index is None:
                mark.index = self.n_samples
                self._marks = [m for m in self._marks if m is not mark]
            return mark.index

    # -- the recorder thread ------------------------------------------------------------------
    def _run(self) -> None:
        with self._part:
            while True:
                self._item.clear()
                try:
                    chunk = self._q.get_nowait()
                except queue.Empty:
                    if self._stopping:
                        return
                    self.clock.wait(self._item, 3600.0)
                    continue
                if self.error is None:
                    try:
                        self._record(chunk)
                    except BaseException as e:   # a full disk: the engine stops the run
                        self.error = e
                        if self.on_error is not None:
                            self.on_error()

    def _extend(self, counter: np.ndarray, t_rx_s: float) -> np.ndarray:
        """The unit's counter continued past its wraps; whole wraps between two reads (a long
        silence) are resolved by the receive times once the tick is known."""
        wraps = 0
        tick, prev = self._pairs.tick_s, self._c_ext
        if prev is not None and tick and self._t_last_rx is not None:
            step = (int(counter[0]) - prev) % COUNTER_WRAP
            wraps = max(0, int(round(((t_rx_s - self._t_last_rx) / tick - step) / COUNTER_WRAP)))
        return extend_counter(counter, prev, wraps)

    def _record(self, chunk: ImuChunk) -> None:
        w = self.writer
        t_rx = chunk.t_s - self.t0_s          # session time
        w.append_raw(chunk.raw, t_rx)
        s = chunk.samples
        k = len(s)
        if k:
            c_ext = self._extend(np.asarray(s.counter), t_rx)
            self._count_timing(c_ext, t_rx)
            self._c_ext, self._t_last_rx = int(c_ext[-1]), t_rx
            self._pairs.add(int(c_ext[-1]), t_rx)
            # Receive time of each sample, back-dated at the nominal interval within one read
            # (packets that arrive together); the counter-based model replaces it on reading.
            t_host = t_rx - self.dt_s * np.arange(k - 1, -1, -1)
            last = self.last_t_s
            if last is not None and t_host[0] <= last:
                t_host = last + (t_rx - last) * np.arange(1, k + 1) / k
            w.append_imu(t_host, s.counter, c_ext, s.rate_dps, s.accel_mps2, s.temp_c)
            with self._lock:
                for m in self._marks:
                    if m.index is None and t_host[-1] >= m.t_s:
                        m.index = self.n_samples + int(np.searchsorted(t_host, m.t_s))
                        m.done.set()
                self._marks = [m for m in self._marks if m.index is None]
                self.n_samples += k
                self.last_t_s = float(t_host[-1])
                self._last_t_host = t_host
                self.last_temp_c = float(s.temp_c[-1])
        if self.stats is not None:
            st = self.stats()
            w.set_quality(st.good_packets, st.bad_packets, st.skipped_bytes)
        w.set_timing(self.timing.to_dict())
        w.maybe_flush()
        self.memory.maybe_sample(t_rx)

    def _count_timing(self, c_ext: np.ndarray, t_rx: float) -> None:
        q = self.timing
        prev = self._c_ext
        d = np.diff(c_ext if prev is None else np.concatenate([[prev], c_ext]))
        q.samples += len(c_ext)
        q.duplicates += int(np.count_nonzero(d == 0))
        tick = self._pairs.tick_s
        if tick and len(d):
            # A counter cannot run ahead of the clock: a jump the receive times do not allow is
            # a counter that went back (a restarted unit) and wrapped round to look ahead.
            if prev is not None and self._t_last_rx is not None:
                ahead_s = (c_ext[0] - prev) * tick - (t_rx - self._t_last_rx)
                if ahead_s > 0.5:
                    q.backward += 1
                    d = d[1:]
            if len(d):
                q.gaps += int(np.count_nonzero(d * tick > 1.5 * self.dt_s))
                q.longest_interval_s = max(q.longest_interval_s, float(d.max() * tick))

    def close(self) -> dict | None:
        """Wait for the queue to drain, stop the thread, return the fitted clock model."""
        self._stopping = True
        self._item.set()
        deadline = time.monotonic() + 30.0
        while self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.005)             # the queue drains without clock time passing
            self._item.set()
        self._thread.join(timeout=1.0)
        return self._pairs.fit()


SLOW_WINDOW_S = 5.0     # telemetry below half its rate for this long is said and recorded


class TablePoller:
    """Reads the table's position, rate and interlocks at `rate_hz` of clock time on its own
    thread, so a fault is seen within one period whatever step the engine is in.

    While the engine holds the table still (a static warm-up or record: `hold(True)`) it reads
    at `hold_rate_hz` instead. Reads fall on the grid of clock time periodic work shares
    (labkit.core.clock.next_on_grid), so in virtual time they coincide with the engine's looks
    rather than adding lockstep rounds of their own, and never with a step's boundary."""

    def __init__(self, table, writer, clock, t0_s: float, axes, rate_hz: float, on_event=None,
                 hold_rate_hz: float | None = None):
        self.table, self.writer, self.clock, self.t0_s = table, writer, clock, t0_s
        self.axes = list(axes)
        self.moving_rate_hz = float(rate_hz)
        self.hold_rate_hz = float(hold_rate_hz if hold_rate_hz is not None else rate_hz)
        self.rate_hz = self.moving_rate_hz        # the rate in force
        self.period_s = 1.0 / rate_hz
        self.holding = False
        self.on_event = on_event            # called (from this thread) when fault/error is set
        self.servoed: set[str] = set()
        self.fault: str | None = None
        self.error: Exception | None = None          # the table link (repeated read failures)
        self.write_error: Exception | None = None    # the session (telemetry not written)
        self.latest = None
        self.n = 0
        self.history = TelemetryRing()
        # called (from this thread) with a message and its level, to be recorded and shown
        self.on_warning: Callable[[str, str], None] | None = None
        self.slow = False                   # the rate is below half its target (warned)
        self._t_start_s = 0.0
        self._read_times: collections.deque = collections.deque()   # the last SLOW_WINDOW_S
        self._stop = wake_event(clock)          # set by halt/stop, and by a faster rate
        self._halted = False
        self._rate_lock = threading.Lock()
        self._rate_changed = False
        self._reschedule = True              # the first read too waits for the grid
        self._part = clock.participant("table-telemetry")
        self._thread = threading.Thread(target=self._run, name="table-telemetry", daemon=True)

    def start(self):
        self._thread.start()

    def halt(self):
        """No query after the one in flight (if any); returns at once. The safe stop follows
        with the table link to itself."""
        self._halted = True
        self._stop.set()

    def stop(self):
        self._halted = True
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)

    def hold(self, holding: bool) -> None:
        """The table is held still (True) or may move (False). Going back to the moving rate
        ends the slow wait: the next read is the moving grid's next instant, not this one,
        where the engine is acting (its next step, or a stop) and a read would race it."""
        with self._rate_lock:
            if holding == self.holding:
                return
            self.holding = holding
            self.rate_hz = self.hold_rate_hz if holding else self.moving_rate_hz
            self.period_s = 1.0 / self.rate_hz
            self._rate_changed = True
        if not holding and self.hold_rate_hz < self.moving_rate_hz:
            self._reschedule = True
            self._stop.set()                 # not a stop: the wait ends, the loop re-plans

    def _next_read(self, now: float) -> float:
        """The first instant of the rate's grid after `now` (labkit.core.clock.next_on_grid)."""
        return next_on_grid(now, self.period_s)

    def _run(self):
        with self._part:
            next_t = self.clock.now()
            self._t_start_s = next_t - self.t0_s
            failures = 0
            while not self._halted:
                self._stop.clear()
                if self._halted:
                    break
                if self._reschedule:
                    self._reschedule = False
                    now = self.clock.now()
                    next_t = self._next_read(now)
                    self.clock.wait(self._stop, next_t - now)
                    continue
                t_read = self.clock.now()
                try:
                    st, interlocks = self.table.read_with_interlocks()
                    # Stamp at the middle of the round trip: at high clock speed a query spans
                    # a noticeable amount of simulated time.
                    t_s = 0.5 * (t_read + self.clock.now()) - self.t0_s
                    pos = np.array([[st.position_deg[a] for a in self.axes]])
                    rate = np.array([[st.rate_dps[a] for a in self.axes]])
                    self.latest = (t_s, st)
                    self.history.append(t_s, pos[0], rate[0])
                    self._read_times.append(t_s)
                    self.n += 1
                    failures = 0
                    for a in sorted(self.servoed):
                        if interlocks.get(a) == "fault":
                            self.fault = f"table {a} axis interlock fault"
                            self.servoed.discard(a)
                            self._notify()
                    self._write(t_s, pos, rate)
                except Exception as e:  # a lost link shows as repeated failures, not one hiccup
                    failures += 1
                    if failures >= 3 and self.error is None:
                        self.error = e
                        self._notify()
                with self._rate_lock:
                    if self._rate_changed:      # the slow-rate window restarts at the new rate
                        self._rate_changed = False
                        self._read_times.clear()
                        self._t_start_s = self.clock.now() - self.t0_s
                        self.slow = False
                self._watch_rate()
                # The grid instant after this read's own (a read woken early by hold(False) is
                # its own instant; a late one keeps the cadence and catches up).
                now = self.clock.now()
                next_t = self._next_read(min(next_t, t_read))
                if next_t < now - 1.0:    # fell far behind (a slow link): resume from now
                    next_t = self._next_read(now)
                if next_t > now:
                    self.clock.wait(self._stop, next_t - now)

    def _write(self, t_s, pos, rate) -> None:
        """Into the session; a failure there is the session's, not the table link's (the
        table is still watched, for its faults, until the engine stops)."""
        if self.write_error is not None:
            return
        try:
            self.writer.append_telemetry(np.array([t_s]), pos, rate)
            self.writer.maybe_flush()
        except Exception as e:  # noqa: BLE001 - a full disk: the engine stops the run
            self.write_error = e
            self._notify()

    def _notify(self):
        if self.on_event is not None:
            self.on_event()

    def _watch_rate(self) -> None:
        """Say when the reads over the last SLOW_WINDOW_S of clock time fall below half the
        target rate (a slow controller link), and when they are back: a fault would then be
        seen late, and the segments' attitude fits rest on fewer read-backs."""
        now = self.clock.now() - self.t0_s
        reads = self._read_times
        while reads and reads[0] <= now - SLOW_WINDOW_S:
            reads.popleft()
        if now - self._t_start_s < SLOW_WINDOW_S:
            return
        rate = len(reads) / SLOW_WINDOW_S
        slow = rate < 0.5 * self.rate_hz
        if slow != self.slow:
            self.slow = slow
            if self.on_warning is not None:
                self.on_warning(
                    f"table telemetry at {rate:.1f} Hz over the last {SLOW_WINDOW_S:g} s, below "
                    f"half its {self.rate_hz:g} Hz (a slow controller link?): faults are seen "
                    "late" if slow else
                    f"table telemetry back at {rate:.1f} Hz (target {self.rate_hz:g} Hz)",
                    "warning" if slow else "info")

    def rate_achieved_hz(self, window_s: float = 5.0) -> float | None:
        t, _, _ = self.history.last(int(self.rate_hz * window_s) + 1)
        if len(t) < 2:
            return None
        return (len(t) - 1) / (t[-1] - t[0]) if t[-1] > t[0] else None

    def fit_segment(self, t_start_s: float, t_end_s: float):
        """Least-squares (position at t_start, rate) per axis over a segment's telemetry.

        Averaging many read-backs removes the timing jitter of a single one.
        """
        t, pos, _ = self.history.between(t_start_s, t_end_s)
        if len(t) < 3:
            return None
        t = t - t_start_s
        pos = np.unwrap(np.deg2rad(pos), axis=0)
        a = np.stack([np.ones_like(t), t], -1)
        coef, *_ = np.linalg.lstsq(a, pos, rcond=None)
        return wrap_deg(np.rad2deg(coef[0])), np.rad2deg(coef[1])


class TelemetryRing:
    """The latest telemetry rows in fixed memory (about 80 min at 12.5 Hz), for fits and checks."""

    def __init__(self, capacity: int = 60_000):
        self.t = np.full(capacity, np.nan)
        self.pos = np.zeros((capacity, 3))
        self.rate = np.zeros((capacity, 3))
        self.n = 0
        self.lock = threading.Lock()

    def append(self, t_s, pos, rate):
        with self.lock:
            i = self.n % len(self.t)
            self.t[i], self.pos[i], self.rate[i] = t_s, pos, rate
            self.n += 1

    def _ordered(self):
        k, cap = self.n, len(self.t)
        idx = np.arange(k) if k <= cap else (np.arange(k - cap, k) % cap)
        return self.t[idx], self.pos[idx], self.rate[idx]

    def between(self, t0_s, t1_s):
        with self.lock:
            t, pos, rate = self._ordered()
        m = (t >= t0_s) & (t <= t1_s)
        return t[m], pos[m], rate[m]

    def last(self, n: int):
        with self.lock:
            t, pos, rate = self._ordered()
        return t[-n:], pos[-n:], rate[-n:]
