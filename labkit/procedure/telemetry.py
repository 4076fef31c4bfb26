"""Table telemetry: position, rate and interlocks read at a fixed cadence of clock time on a
thread of its own, so a fault is seen within one period whatever step the engine is in, and
the latest reads kept in fixed memory for the segments' attitude fits and the checks.
"""
from __future__ import annotations

import collections
import threading
from typing import Callable

import numpy as np

from labkit.core.angles import wrap_deg
from labkit.core.clock import next_on_grid, wake_event
from labkit.instruments.monitor import AxisRead, StepExpect, check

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
        # What the plan allows the table to do now (labkit.instruments.monitor); every read is
        # held against it. None: not watched (before the start lines, during the safe stop).
        self.expect: StepExpect | None = None
        self._previous: tuple | None = None       # (step, t_s, reads, took_s): accelerations
        # called (from this thread) with each read: (t_s, {axis: AxisRead}, the index of the
        # step it is held to, how long its round trip took), e.g. for the guardian
        self.on_read: Callable[[float, dict, int | None, float], None] | None = None
        self.on_tick: Callable[[], None] | None = None      # after every read (the disk's look)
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
        self._reschedule_at: float | None = None   # the instant hold(False) chose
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
            # The instant is chosen now, at the rate just set: the engine may hold again at
            # this very instant (the next step is static too), before or after this thread
            # has looked, as the machine orders them.
            self._reschedule_at = self._next_read(self.clock.now())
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
                    next_t = self._reschedule_at if self._reschedule_at is not None \
                        else self._next_read(now)
                    self._reschedule_at = None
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
                    self._hold_to_plan(t_s, st, interlocks, self.clock.now() - t_read)
                    if self.on_tick is not None:
                        self.on_tick()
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

    def watch(self, expect: StepExpect | None) -> None:
        """Hold every read from now on to `expect` (a new step; None: stop watching). No
        acceleration is taken across the change: the step before allowed another."""
        self._previous = None
        self.expect = expect

    def _hold_to_plan(self, t_s: float, st, interlocks: dict, took_s: float) -> None:
        reads = {a: AxisRead(st.position_deg[a], st.rate_dps[a], interlocks.get(a, "?"))
                 for a in self.axes}
        expect, previous = self.expect, self._previous      # watch() may change them meanwhile
        if self.on_read is not None:
            self.on_read(t_s, reads, expect.index if expect is not None else None, took_s)
        if expect is None or self.fault is not None:
            return
        # an acceleration only from a read held to the same step (never across a step change)
        held = previous[1:] if previous is not None and previous[0] == expect.index else None
        bad = check(expect, t_s, reads, held, took_s)
        self._previous = (expect.index, t_s, reads, took_s)
        if bad:
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            self.fault = f"the table is not doing what the plan commands: {bad[0]}{more}"
            self._notify()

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
