"""How the unit's bytes reach the host: the read pattern of a USB-serial adapter and a busy PC.

Nothing documents the bench's link (docs/imu400.md): a host may get each packet as it is sent,
or packets in bursts some time after they were sent, when its adapter's latency timer expires
or its scheduler gets round to the read. The simulator therefore takes the pattern as a
parameter (`ReadPattern`), and the tests sweep it.

A continuous stream is cut into deliveries of `samples_min`..`samples_max` consecutive samples;
each reaches the host `latency_min_s`..`latency_max_s` after its last sample was sent (uniform
draws), and with a `usb_latency_timer_s` only at the adapter timer's ticks. Replies to polls
reach it the same latency after the poll. Bytes keep their order (an adapter is a FIFO). The
draws come from one seeded stream consumed delivery by delivery, in blocks of fixed size, so a
seed gives the same deliveries however the simulator's loop batches its samples.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from labkit.core.errors import LabkitError

_BLOCK = 1024                      # deliveries drawn at a time (always this many: reproducible)


@dataclass(frozen=True)
class ReadPattern:
    """When the unit's bytes reach the host. All zero (the default): at once, so each read
    gets every byte sent before it."""

    samples_min: int = 0           # a delivery of a continuous stream holds this many samples..
    samples_max: int = 0           # ..up to this many (0: no grouping)
    latency_min_s: float = 0.0     # it reaches the host this long after its last sample..
    latency_max_s: float = 0.0     # ..up to this long
    usb_latency_timer_s: float = 0.0   # the adapter forwards at its timer's ticks (0: none)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise LabkitError(f"ReadPattern.{f.name}: expected a number >= 0, got {v!r}")
        if self.samples_max < self.samples_min:
            raise LabkitError(f"ReadPattern.samples_max: {self.samples_max} is below "
                              f"samples_min {self.samples_min}")
        if self.latency_max_s < self.latency_min_s:
            raise LabkitError(f"ReadPattern.latency_max_s: {self.latency_max_s} is below "
                              f"latency_min_s {self.latency_min_s}")
        if self.samples_min == 0 and self.samples_max > 0:
            object.__setattr__(self, "samples_min", 1)

    @property
    def active(self) -> bool:
        return bool(self.samples_max or self.latency_max_s or self.usb_latency_timer_s)

    def to_dict(self) -> dict:
        return asdict(self)



# A simulated unit's entry (a station units entry's sim_errors) may set, beside the error
# model's fields, the counter, its poll reply's latch and the read pattern under these names.
COUNTER_KEYS = ("counter_tick_s", "counter_rollover", "counter_step", "poll_latch_s")
PATTERN_KEYS = {"read_samples_min": "samples_min", "read_samples_max": "samples_max",
                "read_latency_min_s": "latency_min_s", "read_latency_max_s": "latency_max_s",
                "usb_latency_timer_s": "usb_latency_timer_s"}


@dataclass(frozen=True)
class SimUnitBench:
    """What a simulated unit's entry says beyond its error model: the counter (tick, rollover,
    step), how long after a G it takes the sample it answers with, and how its bytes reach the
    host. None: the simulator's defaults."""

    counter_tick_s: float | None = None
    counter_rollover: int | None = None
    counter_step: int | None = None
    pattern: ReadPattern = ReadPattern()
    poll_latch_s: float | None = None      # a G's reply: the newest sample this long after it

    def simulator_kwargs(self) -> dict:
        out = {k: getattr(self, k) for k in COUNTER_KEYS if getattr(self, k) is not None}
        out = {{"counter_tick_s": "tick_s"}.get(k, k): v for k, v in out.items()}
        if self.pattern.active:
            out["read_pattern"] = self.pattern
        return out


def split_sim_unit(values: dict) -> tuple[dict, SimUnitBench]:
    """A simulated unit's mapping -> (the ImuErrorModel fields, the counter and read pattern).
    Raises LabkitError naming a bad counter or read-pattern value."""
    errors, counter, pattern = {}, {}, {}
    for k, v in dict(values or {}).items():
        if k in COUNTER_KEYS:
            counter[k] = v
        elif k in PATTERN_KEYS:
            pattern[PATTERN_KEYS[k]] = v
        else:
            errors[k] = v
    for k, v in counter.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise LabkitError(f"ImuSimulator.{k}: expected a number, got {v!r}")
    tick = counter.get("counter_tick_s")
    if tick is not None and not tick > 0:
        raise LabkitError(f"ImuSimulator.counter_tick_s: must be > 0, got {tick!r}")
    roll = counter.get("counter_rollover")
    if roll is not None and not (float(roll).is_integer() and 2 <= roll <= 1 << 16):
        raise LabkitError(f"ImuSimulator.counter_rollover: a whole number 2..65536, got {roll!r}")
    latch = counter.get("poll_latch_s")
    if latch is not None and not 0 <= latch < 1:
        raise LabkitError(f"ImuSimulator.poll_latch_s: must be 0 <= s < 1, got {latch!r}")
    step = counter.get("counter_step")
    if step is not None and not (float(step).is_integer() and step != 0):
        raise LabkitError(f"ImuSimulator.counter_step: a non-zero whole number, got {step!r}")
    for k, v in pattern.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise LabkitError(f"ReadPattern.{k}: expected a number, got {v!r}")
    rp = ReadPattern(**{k: (int(v) if k.startswith("samples") else float(v))
                        for k, v in pattern.items()})
    return errors, SimUnitBench(None if tick is None else float(tick),
                                None if roll is None else int(roll),
                                None if step is None else int(step), rp,
                                None if latch is None else float(latch))


class Deliveries:
    """The instant each sample (or poll reply) reaches the host, for one ReadPattern."""

    def __init__(self, pattern: ReadPattern, seed: np.random.SeedSequence, t_on_s: float,
                 rate_hz: float):
        s_stream, s_poll = seed.spawn(2)
        self._rng, self._rng_poll = np.random.default_rng(s_stream), np.random.default_rng(s_poll)
        self.p, self.t_on_s, self.fs = pattern, float(t_on_s), float(rate_hz)
        self._ends = np.empty(0, np.int64)      # last sample index of each drawn delivery
        self._lat = np.empty(0)
        self._first = 0                          # delivery index of _ends[0]
        self._last_release = -math.inf
        self._poll_lat: np.ndarray = np.empty(0)

    def _draw_block(self) -> None:
        lo, hi = max(1, self.p.samples_min), max(1, self.p.samples_max)
        sizes = self._rng.integers(lo, hi + 1, _BLOCK)
        lat = self._rng.uniform(self.p.latency_min_s, self.p.latency_max_s, _BLOCK)
        start = int(self._ends[-1]) + 1 if self._ends.size else 0
        self._ends = np.concatenate([self._ends, start - 1 + np.cumsum(sizes)])
        self._lat = np.concatenate([self._lat, lat])

    def _timer(self, t: np.ndarray) -> np.ndarray:
        tick = self.p.usb_latency_timer_s
        if tick <= 0:
            return t
        return self.t_on_s + np.ceil((t - self.t_on_s) / tick - 1e-9) * tick

    def stream(self, k: np.ndarray) -> np.ndarray:
        """Arrival instants of continuous-stream samples with indices k (increasing, from the
        last one asked on: each sample is asked once)."""
        k = np.asarray(k, np.int64)
        while not self._ends.size or self._ends[-1] < k[-1]:
            self._draw_block()
        g = np.searchsorted(self._ends, k)
        t_end = self.t_on_s + self._ends[g] / self.fs
        out = np.maximum.accumulate(np.maximum(self._timer(t_end + self._lat[g]),
                                               self._last_release))
        self._last_release = float(out[-1])
        done = int(g[0])                         # deliveries before this batch are behind us
        if done > _BLOCK:
            self._ends, self._lat = self._ends[done:], self._lat[done:]
        return out

    def stream_next(self, k_next: int) -> float:
        """When the delivery holding sample k_next will arrive (it is drawn already or now)."""
        while not self._ends.size or self._ends[-1] < k_next:
            self._draw_block()
        g = int(np.searchsorted(self._ends, k_next))
        t = self.t_on_s + self._ends[g] / self.fs + self._lat[g]
        return max(float(self._timer(np.array([t]))[0]), self._last_release)

    def reply(self, t_asked_s: float) -> float:
        """Arrival of a reply to a command received at t_asked_s (a poll's packet)."""
        if not self._poll_lat.size:
            self._poll_lat = self._rng_poll.uniform(self.p.latency_min_s, self.p.latency_max_s,
                                                    _BLOCK)
        lat, self._poll_lat = float(self._poll_lat[0]), self._poll_lat[1:]
        t = float(self._timer(np.array([t_asked_s + lat]))[0])
        self._last_release = max(self._last_release, t)
        return self._last_release

    def now(self, t_s: float) -> float:
        """Arrival of bytes sent at t_s with no latency of their own (a command's reply): after
        what the adapter already holds."""
        self._last_release = max(self._last_release, float(t_s))
        return self._last_release
