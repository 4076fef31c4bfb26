"""Acquisition: the IMU stream and the table telemetry into the session, off the engine's thread.

The IMU driver's reader hands each chunk to `ImuAcquisition`, which only queues it (a bounded
queue: the serial reader never waits on the disk); one recorder thread writes the raw bytes and
samples, extends the unit's 16-bit counter, counts timing faults and keeps what the clock model
needs. At the end the recorder fits the clock model from what it holds; nothing written is read
back or rewritten. The table's telemetry is labkit.procedure.telemetry.
"""
from __future__ import annotations

import math
import queue
from collections import deque
import threading
import time
from dataclasses import dataclass
import numpy as np

from labkit.core.clock import wake_event
from labkit.instruments.imu400_clock import (FLAG_AMBIGUOUS, FLAG_CONFLICT, READ_LATENCY_MAX_S,
                                             CounterUnwrapper, fit_clock_envelope)
from labkit.instruments.imu400_codec import PACKET_LEN
from labkit.instruments.imu400_polls import PollMatcher, SendPairs, clock_model_from_polls
from labkit.instruments.protocols import ImuChunk
from labkit.procedure.memtrace import MemoryTrace

QUEUE_CHUNKS = 4096          # ~30 s of 133 Hz stream in typical reads; a full queue blocks the reader
CLOCK_BIN_S = 1.0 / 64       # one (counter, receive time) pair kept per bin: the earliest-arriving
CLOCK_PAIRS_MAX = 1 << 16    # 17 min of 1/64 s bins (1 MB); then bins merge to 1/32 s, 1/16 s, ...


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
    ambiguous_reads: int = 0          # several whole-wrap counts fitted the receive times
    conflict_reads: int = 0           # the receive times overruled the bytes and nominal rate
    clock: str = ""                   # how the sample times were obtained (set at the end)

    @property
    def faults(self) -> int:
        return self.backward + self.duplicates + self.gaps

    def to_dict(self) -> dict:
        return {"samples": self.samples, "backward": self.backward, "duplicates": self.duplicates,
                "gaps": self.gaps, "longest_interval_s": self.longest_interval_s,
                "faults": self.faults, "ambiguous_reads": self.ambiguous_reads,
                "conflict_reads": self.conflict_reads, "clock": self.clock}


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
        self._fixed_tick = False                # the tick is given (add's tick_s)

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
        if self.tick_s is not None and not self._fixed_tick and self.n >= 32 \
                and self.n & (self.n - 1) == 0:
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

    def add(self, c: int, t_rx_s: float, tick_s: float | None = None) -> None:
        """One read's last sample. tick_s: the tick as the unwrapper knows it (from the byte
        count, far better than a few seconds of receive times), which then ranks the reads."""
        if tick_s is not None and tick_s > 0:
            self.tick_s = tick_s
            self._fixed_tick = True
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

    def fit(self, latency_max_s: float = READ_LATENCY_MAX_S,
            nominal_tick_s: float | None = None) -> dict | None:
        """The clock under the kept pairs (fit_clock_envelope), with whether it is applied to
        the sample times and, when it is not, why."""
        c, t = self.counter.astype(float), self.t_rx_s.copy()
        if len(c) < 2 or np.ptp(c) == 0:
            return None
        fit = fit_clock_envelope(c, t, latency_max_s, nominal_tick_s=nominal_tick_s)
        model = fit.to_dict()
        model["basis"] = (f"host receive time, lower envelope of the earliest read per "
                          f"{self.bin_s:g} s")
        model["latency_max_s"] = float(latency_max_s)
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
        self._last_t_host: np.ndarray = np.empty(0)   # mark times of the last read's samples
        self._last_host: float | None = None           # host time given to the last sample
        self._pairs = ClockPairs()
        self._polls: PollMatcher | None = None          # polled: which G each reply answers
        self._send_pairs = SendPairs()
        self._unwrap: CounterUnwrapper | None = None
        self._read_ends: deque = deque(maxlen=16)      # (stream bytes at a read's end, its time)
        self.latency_max_s = READ_LATENCY_MAX_S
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

    def _last_sample_rx(self, chunk: ImuChunk, t_rx_s: float) -> float | None:
        """When the read's last *decoded* sample would have been received had it been the last
        sample of its read. The framing keeps a packet back while a 0xFF inside it could open a
        rival window, so it may come out of a later read than the one that brought its bytes,
        and whole packets may follow it in that read, each sent one interval later (continuous;
        a polled reply after it tells nothing: None)."""
        ends = self._read_ends
        if chunk.stream_bytes is not None:
            if ends and chunk.stream_bytes < ends[-1][0]:
                ends.clear()                          # a new stream: offsets start again
            ends.append((chunk.stream_bytes, t_rx_s))
        if chunk.offsets is None or chunk.stream_bytes is None or not len(chunk.offsets):
            return t_rx_s
        end = int(chunk.offsets[-1]) + PACKET_LEN
        for read_end, t in ends:                      # the read that brought its last byte
            if read_end >= end:
                behind = (read_end - end) // PACKET_LEN
                if behind <= 0:
                    return t
                return None if chunk.mode == "polled" else t - behind * self.dt_s
        return t_rx_s

    def _extend(self, chunk: ImuChunk, t_rx_s: float | None) -> tuple[np.ndarray, int]:
        """The unit's counter continued past its wraps from every step of the read, the bytes
        and the receive time (labkit.instruments.imu400_clock), and the read's flag."""
        u = self._unwrap
        continuous = chunk.mode != "polled"
        if u is None:
            u = self._unwrap = CounterUnwrapper(
                self.dt_s, continuous=continuous, rollover=chunk.counter.rollover,
                tick_s=chunk.counter.tick_s, latency_max_s=self.latency_max_s)
        elif u.continuous != continuous or u.interval_s != self.dt_s:
            u.new_stream(self.dt_s, continuous)
        return u.extend(chunk.samples.counter, t_rx_s, chunk.offsets)

    def _record(self, chunk: ImuChunk) -> None:
        w = self.writer
        t_rx = chunk.t_s - self.t0_s          # session time
        w.append_raw(chunk.raw, t_rx)
        if chunk.polls is not None:           # every read's word of the G's, samples or not
            self._polls = self._polls or PollMatcher(self.dt_s)
            self._polls.add(chunk.polls, self.dt_s, chunk.stream_bytes, chunk.t_s)
        s = chunk.samples
        k = len(s)
        if k:
            t_last = self._last_sample_rx(chunk, t_rx)
            c_ext, flag = self._extend(chunk, t_last)
            self.timing.ambiguous_reads += flag == FLAG_AMBIGUOUS
            self.timing.conflict_reads += flag == FLAG_CONFLICT
            self._count_timing(c_ext, t_rx)
            self._c_ext, self._t_last_rx = int(c_ext[-1]), t_rx
            if t_last is not None:
                self._pairs.add(int(c_ext[-1]), t_last,
                                self._unwrap.tick_s if self._unwrap else None)
            # Receive time of each sample, back-dated at the nominal interval within one read
            # (packets that arrive together); the counter-based model replaces it on reading.
            t_host = t_rx - self.dt_s * np.arange(k - 1, -1, -1)
            if chunk.polls is not None:
                t_host = self._stamp_polls(chunk, c_ext, t_host, t_rx)
            last = self._last_host
            if last is not None and t_host[0] <= last:
                t_host = last + (t_rx - last) * np.arange(1, k + 1) / k
            self._last_host = float(t_host[-1])
            w.append_imu(t_host, s.counter, c_ext, s.rate_dps, s.accel_mps2, s.temp_c,
                         time_flag=np.full(k, flag, np.uint8))
            # Marks (a record's bounds) go by the samples' times as the unit's counter tells
            # them so far (its running lower envelope), not by when the reads came: a read
            # 80 ms late would otherwise move a record's bounds by ten samples.
            t_mark = self._unwrap.predict(c_ext) if self._unwrap is not None else None
            if t_mark is None:
                t_mark = t_host
            elif self.last_t_s is not None and t_mark[0] <= self.last_t_s:
                t_mark = np.maximum(t_mark, self.last_t_s + 1e-9)   # a floor found lower
            with self._lock:
                for m in self._marks:
                    if m.index is None and t_mark[-1] >= m.t_s:
                        m.index = self.n_samples + int(np.searchsorted(t_mark, m.t_s))
                        m.done.set()
                self._marks = [m for m in self._marks if m.index is None]
                self.n_samples += k
                self.last_t_s = float(t_mark[-1])
                self._last_t_host = t_mark
                self.last_temp_c = float(s.temp_c[-1])
        if self.stats is not None:
            st = self.stats()
            w.set_quality(st.good_packets, st.bad_packets, st.skipped_bytes)
        w.set_timing(self.timing.to_dict())
        w.maybe_flush()
        self.memory.maybe_sample(t_rx)

    def _stamp_polls(self, chunk: ImuChunk, c_ext, t_host, t_rx: float) -> np.ndarray:
        """Polled replies: their G's send instant plus the unit's response delay (the matcher's
        G, or the one their counter predicts); the receive time only before either is known.
        The replies stamped from their own G are what the clock model is fitted through."""
        m, polls = self._polls, chunk.polls
        assert m is not None and polls is not None      # _record saw the chunk's G's first
        tick = self._unwrap.tick_s if self._unwrap is not None else None
        sent, own, arrived = m.match(chunk.offsets, c_ext, tick, chunk.t_s)
        t = sent - self.t0_s + polls.delay_s
        self._send_pairs.add(c_ext[own], t[own], arrived[own] - self.t0_s)
        return np.where(np.isfinite(t), t, t_host)

    def _count_timing(self, c_ext: np.ndarray, t_rx: float) -> None:
        q = self.timing
        prev = self._c_ext
        d = np.diff(c_ext if prev is None else np.concatenate([[prev], c_ext]))
        q.samples += len(c_ext)
        q.duplicates += int(np.count_nonzero(d == 0))
        tick = self._unwrap.tick_s if self._unwrap is not None else None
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
        u = self._unwrap
        # a continuous stream's tick from its byte count is a check on the fitted one
        by_bytes = u.tick_s if u is not None and u.continuous and u.tick_learnt_from_bytes \
            else None
        model = None
        if self._polls is not None:         # polled replies: their G's send instants
            model = clock_model_from_polls(self._polls, self._send_pairs)
        if model is None:
            model = self._pairs.fit(self.latency_max_s, by_bytes)
        if model is not None:
            u = self._unwrap
            polled = model.get("method") == "poll send time"
            # (a polled counter is checked against the G's send instants, not the nominal rate
            # a busy host's poller does not keep)
            why = u.stats.inconsistency() if u is not None and not polled else ""
            if why and model["applied_to_t_s"]:
                model["applied_to_t_s"], model["refused"] = False, why
            model["unwrap"] = {**u.stats.to_dict(), "rollover": u.rollover,
                               "note": u.note} if u is not None else {}
            host = "host times (poll send time + response delay)" if polled else \
                "host receive times"
            self.timing.clock = ("unit counter through the clock model"
                                 + (f" ({model['basis']})" if polled else "")
                                 if model["applied_to_t_s"] else
                                 f"{host} (clock model refused: {model['refused']})")
            try:
                self.writer.set_timing(self.timing.to_dict())
                if not model["applied_to_t_s"]:
                    self.writer.add_event(self.last_t_s or 0.0, "warning",
                                          f"IMU clock model refused, sample times are {host}: "
                                          f"{model['refused']}")
            except Exception:  # noqa: BLE001 - a closed or failing writer: the model still returns
                pass
        return model
