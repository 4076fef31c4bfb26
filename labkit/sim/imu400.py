"""Byte-exact Crossbow IMU400CD emulator on a pseudo-terminal.

The unit samples its sensors at `output_rate_hz` of simulated time from power-on, whatever the
mode; continuous mode sends every sample, polled mode (`G`) sends the latest one. Each loop of the
serving thread generates, in one vectorised batch, every sample instant up to world.clock.now(),
so the emulator keeps pace at any clock speed. The driver opens `path` like a USB serial adapter.
"""
from __future__ import annotations

import errno
import math
import os
import select
import threading
import tty
from dataclasses import dataclass, field

import numpy as np

from labkit.core.simulated import SIMULATOR_MARK
from labkit.instruments.imu400_codec import PACKET_LEN, ImuUnit, counts_from_si, encode_packets
from labkit.sim.imu_errors import ImuErrorModel, ImuTurnOn, SensorProcess
from labkit.sim.imu_link import Deliveries, ReadPattern
from labkit.sim.world import World

DEFAULT_TICK_S = 1.0 / 7372.8      # the real unit's tick is undocumented; the driver fits it
DEFAULT_ROLLOVER = 1 << 16         # so is where it rolls over
_MAX_BATCH = 20000
_MAX_PENDING_BYTES = 4 << 20       # a host that stops reading loses the oldest bytes, like a UART


def counter_values(t_s, t_on_s: float, tick_s: float, counter0: int, step: int = 1,
                   rollover: int = DEFAULT_ROLLOVER) -> np.ndarray:
    """The unit's time field at instants t_s: counter0 + step per whole tick since power-on,
    rolling over at `rollover`."""
    ticks = np.floor((np.asarray(t_s, float) - t_on_s) / tick_s + 1e-9).astype(np.int64)
    return (counter0 + step * ticks) % rollover


@dataclass(frozen=True)
class ImuFaults:
    corrupt_byte_rate: float = 0.0           # probability that a streamed byte is altered
    drop_byte_rate: float = 0.0              # probability that a streamed byte is lost
    link_loss_at_s: float | None = None      # simulated time from which the unit goes silent
    close_port_at_s: float | None = None     # simulated time at which the pty is closed


@dataclass
class PacketLog:
    """Ground truth of every packet sent, in batches (concatenate with `arrays()`)."""

    t_s: list = field(default_factory=list)              # sample instant, simulated s
    counter: list = field(default_factory=list)          # the uint16 time field sent
    corrupted_bytes: list = field(default_factory=list)  # bytes of the packet altered
    dropped_bytes: list = field(default_factory=list)    # bytes of the packet lost
    arrive_s: list = field(default_factory=list)         # when it reaches the host (read pattern)

    def append(self, t_s, counter, corrupted, dropped, arrive_s=None):
        self.t_s.append(np.asarray(t_s, float))
        self.counter.append(np.asarray(counter, np.uint16))
        self.corrupted_bytes.append(np.asarray(corrupted, np.int16))
        self.dropped_bytes.append(np.asarray(dropped, np.int16))
        self.arrive_s.append(np.asarray(t_s if arrive_s is None else arrive_s, float))

    def arrays(self) -> dict:
        def cat(parts, dtype):
            return np.concatenate(parts) if parts else np.empty(0, dtype)
        return {"t_s": cat(list(self.t_s), float), "counter": cat(list(self.counter), np.uint16),
                "corrupted_bytes": cat(list(self.corrupted_bytes), np.int16),
                "dropped_bytes": cat(list(self.dropped_bytes), np.int16),
                "arrive_s": cat(list(self.arrive_s), float)}


@dataclass
class SimTruth:
    turn_on: ImuTurnOn
    bias_accel_mps2: np.ndarray
    bias_gyro_dps: np.ndarray
    tick_s: float
    counter_step: int
    counter0: int
    t_power_on_s: float
    counter_rollover: int
    output_rate_hz: float
    serial_number: int
    firmware: str
    read_pattern: dict = field(default_factory=dict)
    poll_latch_s: float = 0.0                # a G's reply: the newest sample this long after it
    packets: PacketLog = field(default_factory=PacketLog)
    overrun_bytes: int = 0                   # bytes dropped because the host did not read


# The 'v' reply (the unit's version text) says what answers (labkit.core.simulated); the model
# word first, as a unit's own text begins.
SIM_FIRMWARE = f"IMU400CD-200 ({SIMULATOR_MARK}) 1.0"


class ImuSimulator:
    def __init__(self, world: World, *, unit: ImuUnit = ImuUnit(),
                 errors: ImuErrorModel = ImuErrorModel(), serial_number: int = 0x00A1B2C3,
                 firmware: str = SIM_FIRMWARE, seed: int = 0,
                 faults: ImuFaults = ImuFaults(), output_rate_hz: float = 133.0,
                 tick_s: float = DEFAULT_TICK_S, counter_step: int = 1,
                 counter_rollover: int = DEFAULT_ROLLOVER, read_pattern: ReadPattern = ReadPattern(),
                 power_on_at_s: float | None = None, loop_period_s: float = 0.002, hub=None,
                 poll_latch_s: float = 0.0):
        if not 0 <= serial_number < 2 ** 32:
            raise ValueError(f"serial number must fit in 32 bits, got {serial_number}")
        self.world, self.unit, self.errors = world, unit, errors
        self._faults = faults
        self.serial_number, self.firmware = int(serial_number), firmware
        self.output_rate_hz, self.tick_s, self.counter_step = output_rate_hz, tick_s, counter_step
        self.counter_rollover, self.read_pattern = int(counter_rollover), read_pattern
        # Undocumented: how long after a G arrives the unit takes the sample it answers with
        # (0: the newest it has), and sends it
        if not (math.isfinite(poll_latch_s) and 0.0 <= poll_latch_s < 1.0):
            raise ValueError(f"poll_latch_s must be 0 <= s < 1, got {poll_latch_s!r}")
        self.poll_latch_s = float(poll_latch_s)
        self._polls_due: list[float] = []       # instants replies to G's are due (latch > 0)
        self.bytes_received = 0
        self.power_on_at_s, self.loop_period_s = power_on_at_s, loop_period_s
        (s_turn_on, self._seed_noise, s_hit, s_xor, s_drop, s_c0,
         self._seed_link) = np.random.SeedSequence(seed).spawn(7)
        self._rng_turn_on = np.random.default_rng(s_turn_on)
        # one stream per fault decision, consumed byte by byte: reproducible whatever the batching
        self._rng_hit, self._rng_xor, self._rng_drop = map(np.random.default_rng, (s_hit, s_xor, s_drop))
        self._counter0 = int(np.random.default_rng(s_c0).integers(0, 65536)) % self.counter_rollover
        self.path: str | None = None
        self.truth: SimTruth | None = None
        self.error: Exception | None = None
        self.scaled = True
        self.continuous = False
        self._master = self._slave = None
        self._wake_r = self._wake_w = None
        self._close_due = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # In virtual time the hub produces the samples (advance_to, before anyone hears of the
        # new time) and counts every byte either way; otherwise the serving loop keeps up with
        # the wall-based world clock itself.
        self._hub = hub
        self._t_advanced = float("-inf")       # the latest time advance_to produced up to
        self._fault_event: float | None = None
        self._lock = threading.RLock()
        if hub is not None:
            hub.on_advance(self.advance_to)

    @property
    def faults(self) -> ImuFaults:
        return self._faults

    @faults.setter
    def faults(self, faults: ImuFaults) -> None:
        """Faults changed while it runs (tests) are told to the hub at once: a silence watch
        trusts the simulator's word on when its line goes quiet."""
        with self._lock:
            self._faults = faults
            if self._hub is not None and self.truth is not None:
                self._declare()

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)                      # no echo, no line editing: bytes pass unchanged
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._wake_r, self._wake_w = os.pipe()
        self.path = os.ttyname(slave)
        now = self.world.clock.now()
        t_on = now if self.power_on_at_s is None else float(self.power_on_at_s)
        turn_on = self.errors.draw_turn_on(self._rng_turn_on)
        self.truth = SimTruth(turn_on, turn_on.bias_accel_mps2.copy(), turn_on.bias_gyro_dps.copy(),
                              self.tick_s, self.counter_step, self._counter0, t_on,
                              self.counter_rollover, self.output_rate_hz, self.serial_number,
                              self.firmware, self.read_pattern.to_dict(), self.poll_latch_s)
        self._link = (Deliveries(self.read_pattern, self._seed_link, t_on, self.output_rate_hz)
                      if self.read_pattern.active else None)
        self._held: list = []                  # (arrival, bytes) the adapter still holds
        self._sensor = SensorProcess(self.errors, turn_on, self.output_rate_hz, t_on,
                                     self._seed_noise, self.unit.rate_range_dps, self.unit.g_range,
                                     self.unit.g_mps2)
        self._k_next = 0
        self._latest = None                    # (t, counts row) of the newest internal sample
        self._out = bytearray()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="imu400-sim", daemon=True)
        self._thread.start()
        return self.path

    def sensor_truth(self) -> dict:
        """The sensor's applied constants and noise figures (SensorProcess.to_truth_dict), the
        truth a full-model calibration is scored against; {} before start()."""
        sensor = getattr(self, "_sensor", None)
        return sensor.to_truth_dict() if sensor is not None else {}

    def stop(self) -> None:
        self._stop.set()
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")     # the serving loop leaves its select at once
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._close_fds()
        if self._hub is not None:             # a stopped unit foresees nothing
            self._hub.note_next_byte("imu", None)
            self._fault_event = None
            self._hub.set_event("imu-line", None)
            self._hub.set_event("imu-read", None)
            self._hub.set_event("imu-poll", None)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def _close_fds(self):
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass

    # ---------------------------------------------------------------- serving loop
    def _serve(self):
        try:
            while not self._stop.is_set():
                wr = [self._master] if self._out else []
                # In virtual time the hub produces the samples: this loop only answers commands
                # and flushes output, so it sleeps until there is one or the other.
                wait_s = self.loop_period_s if self._hub is None else 0.2
                r, _, _ = select.select([self._master, self._wake_r], wr, [], wait_s)
                if self._stop.is_set():
                    return
                cmds = self._read_commands() if self._master in r else b""
                with self._lock:
                    if self._master is None:
                        return
                    now = self._now(bool(cmds))
                    f = self.faults
                    if self._hub is not None and (self._close_due or any(
                            x is not None and now >= x
                            for x in (f.link_loss_at_s, f.close_port_at_s))):
                        # A dead line ignores commands; advance_to ends it at its exact instant.
                        if cmds:
                            self._count(rx=len(cmds))
                        continue
                    if f.close_port_at_s is not None and now >= f.close_port_at_s:
                        self._close_fds()
                        self._count(rx=len(cmds))
                        return
                    if now >= self.truth.t_power_on_s:   # not powered: the line is dead
                        self._advance(now)
                        if f.link_loss_at_s is not None and now >= f.link_loss_at_s:
                            self._silence()            # silent from here on, commands ignored
                        else:
                            for c in cmds:
                                self._command(bytes([c]), now)
                    self._flush(now)
                    if cmds:
                        self._count(rx=len(cmds))
        except Exception as e:  # kept for tests; the pty stays open so the driver sees silence
            self.error = e

    def _now(self, answering: bool) -> float:
        """In virtual time a command was sent at the hub's chosen time, so what is due up to it
        may go out with the answer; anything else waits for the time every process has heard."""
        if self._hub is None or answering:
            return self.world.clock.now()
        return self._hub.t_released

    def advance_to(self, t_s: float) -> None:
        """Everything the unit sends up to t_s (virtual time: called by the hub). A fault due
        before t_s takes effect at its own instant: what was sent before it arrives."""
        with self._lock:
            self._t_advanced = max(self._t_advanced, t_s)
            if self._close_due:
                self._close_fds()            # after the host has read what came before it
                self._count()
                return
            if self._master is None or self.truth is None or t_s < self.truth.t_power_on_s:
                return
            f = self.faults
            ends = [x for x in (f.link_loss_at_s, f.close_port_at_s) if x is not None and x <= t_s]
            if ends:
                self._advance(min(ends))
                self._flush(min(ends))
                self._count()
                if f.close_port_at_s is not None and f.close_port_at_s <= t_s:
                    # Closed now, the pty would discard what the host has not read yet: the
                    # bytes sent before the instant arrive, and the port closes at the next
                    # step of time (the host has read them by then).
                    self._silence()
                    self._close_due = True
                    return
                self._advance(t_s)           # the unit keeps sampling, the line is silent
                self._silence()
                self._count()
                return
            self._advance(t_s)
            self._flush(t_s)
            self._count()

    def _count(self, rx: int = 0) -> None:
        if self._hub is not None:
            self._declare()
            self._hub.note_sim_io("imu", rx=rx, pending=len(self._out))

    def _declare(self) -> None:
        """Tell the hub what the line will do by itself: its next byte, and the instant a fault
        is due to silence it. Time stops at that instant, so the host reads every byte sent
        before it then, and a silence watch counts from the line's true last byte."""
        t_next = self._next_byte_s()
        self._hub.note_next_byte("imu", t_next)
        if self._link is not None:           # a delivery is an instant the host reads at
            self._hub.set_event("imu-read", t_next if t_next > self._t_advanced else None)
        due = self._polls_due[0] if self._polls_due and self._master is not None else None
        self._hub.set_event("imu-poll", due if due is not None and due > self._t_advanced
                            else None)            # a latched reply leaves at its instant
        f = self.faults
        due = [x for x in (f.link_loss_at_s, f.close_port_at_s)
               if x is not None and x > self._t_advanced]
        t_fault = min(due) if due and self._master is not None else None
        if t_fault != self._fault_event:
            self._fault_event = t_fault
            self._hub.set_event("imu-line", t_fault)

    def _next_byte_s(self) -> float:
        """When the unit writes its next byte unasked: the next sample instant while it streams
        (with a read pattern: the next delivery the adapter holds or will hold), a latched poll
        reply's instant, never once its line is to go dead first (a fault) or while it is
        polled with nothing held or due."""
        t = self._next_stream_byte_s()
        if self._polls_due and not (self._close_due or self._master is None):
            f = self.faults
            due = self._polls_due[0]
            if not any(x is not None and due >= x for x in (f.link_loss_at_s, f.close_port_at_s)):
                t = min(t, due)
        return t

    def _next_stream_byte_s(self) -> float:
        if self._close_due or self._master is None or self.truth is None:
            return float("inf")
        if self._link is not None and self._held:
            t = self._held[0][0]
        elif not self.continuous or self.faults.drop_byte_rate >= 1.0:
            return float("inf")
        elif self._link is not None:
            t = self._link.stream_next(self._k_next)
        else:
            t = self.truth.t_power_on_s + self._k_next / self.output_rate_hz
        f = self.faults
        if any(x is not None and t >= x for x in (f.link_loss_at_s, f.close_port_at_s)):
            return float("inf")
        return t

    def _read_commands(self) -> bytes:
        try:
            data = os.read(self._master, 4096)
            self.bytes_received += len(data)   # tests prove a rejected procedure sent nothing
            return data
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def _silence(self) -> None:
        """The line goes dead: what the unit and the adapter hold never arrives."""
        self._out.clear()
        self._held.clear()
        self._polls_due.clear()

    def _send(self, data: bytes, arrive_s: float | None = None) -> None:
        """Bytes out of the unit; with a read pattern they wait in the adapter until arrive_s
        (None: as soon as what it holds already)."""
        if self._link is None:
            self._out += data
            return
        t = self._link.now(self.world.clock.now()) if arrive_s is None else arrive_s
        if self._held and self._held[-1][0] == t:
            self._held[-1] = (t, self._held[-1][1] + data)
        else:
            self._held.append((t, data))

    def _flush(self, now: float | None = None):
        if self._held and now is not None:
            i = 0
            while i < len(self._held) and self._held[i][0] <= now:
                self._out += self._held[i][1]
                i += 1
            del self._held[:i]
        if not self._out or self._master is None:
            return
        try:
            n = os.write(self._master, self._out)
            del self._out[:n]
            if self._hub is not None and n:
                self._hub.note_sim_io("imu", tx=n, pending=len(self._out))
        except BlockingIOError:
            pass
        if len(self._out) > _MAX_PENDING_BYTES:
            extra = len(self._out) - _MAX_PENDING_BYTES
            del self._out[:extra]
            self.truth.overrun_bytes += extra

    def _command(self, c: bytes, now: float | None = None):
        if c == b"R":                          # reset / ping
            self.continuous = False
            self._send(b"H")
        elif c == b"r":
            self.scaled = False
            self._send(b"R")
        elif c == b"c":
            self.scaled = True
            self._send(b"C")
        elif c == b"P":
            self.continuous = False
        elif c == b"C":
            self.continuous = True             # from the next sample instant on
        elif c == b"G":
            t_g = self.world.clock.now() if now is None else now
            if self.continuous:
                self.continuous = False        # G stops the stream and returns to polled
            elif self.poll_latch_s > 0:
                self._polls_due.append(t_g + self.poll_latch_s)
            else:
                self._reply_poll(t_g)
        elif c == b"S":
            sn = self.serial_number.to_bytes(4, "big")
            self._send(b"\xff" + sn + bytes([sum(sn) & 0xFF]))
        elif c == b"v":
            text = self.firmware.encode("ascii")
            self._send(b"\xff" + text + bytes([sum(text) & 0xFF]))
        elif c == b"b":
            self._send(b"B")
        elif c == b"a":
            self._send(b"A")
        # any other byte: ignored, as a unit does with line noise

    def _reply_poll(self, t_s: float) -> None:
        """A G's reply at t_s: the newest sample by then."""
        if self._latest is not None:
            t, row = self._latest
            arrive = None if self._link is None else self._link.reply(t_s)
            self._emit(np.array([t]), row[None, :], arrive)

    # ---------------------------------------------------------------- samples
    def _advance(self, now: float):
        """Every sample up to now, and the latched poll replies due by then, each with the
        newest sample at its own instant."""
        while self._polls_due and self._polls_due[0] <= now:
            due = self._polls_due.pop(0)
            self._advance_samples(due)
            self._reply_poll(due)
        self._advance_samples(now)

    def _advance_samples(self, now: float):
        t_on, fs = self.truth.t_power_on_s, self.output_rate_hz
        k_end = int(np.floor((now - t_on) * fs))      # last internal sample instant <= now
        while self._k_next <= k_end:
            k = np.arange(self._k_next, min(k_end + 1, self._k_next + _MAX_BATCH))
            self._k_next = int(k[-1]) + 1
            t = t_on + k / fs
            words = self._sample(t)
            self._latest = (t[-1], words[-1])
            if self.continuous:
                self._emit(t, words)

    def _counter(self, t):
        return counter_values(t, self.truth.t_power_on_s, self.tick_s, self._counter0,
                              self.counter_step, self.counter_rollover)

    def _sample(self, t) -> np.ndarray:
        omega_rps, f_mps2 = self.world.imu_inputs(t)
        rate_dps, accel, temp_c = self._sensor.step(t, np.rad2deg(omega_rps), f_mps2)
        counter = self._counter(t)
        if self.scaled:
            return counts_from_si(rate_dps, accel, temp_c, counter, self.unit)
        return self._voltage_counts(rate_dps, accel, temp_c, counter)

    def _voltage_counts(self, rate_dps, accel, temp_c, counter):
        """Voltage mode (labkit assumption for the emulator): 2.5 V +- 2 V over each range."""
        u = self.unit
        v = np.zeros((len(counter), 8))         # column 7 (the counter) is set after the cast
        v[:, 0:3] = 2.5 + 2.0 * rate_dps / u.rate_range_dps
        v[:, 3:6] = 2.5 + 2.0 * accel / (u.g_range * u.g_mps2)
        v[:, 6] = temp_c / u.temp_gain_c_per_v + u.temp_offset_v
        out = np.clip(np.rint(v * u.adc_counts / u.adc_vref_v), 0, u.adc_counts - 1).astype(np.int64)
        out[:, 7] = counter
        return out.astype(np.uint16)

    def _emit(self, t, words, arrive_s: float | None = None):
        """Packets for samples at t; with a read pattern they wait in the adapter until their
        delivery (arrive_s: a poll's reply)."""
        raw = np.frombuffer(encode_packets(words), np.uint8)
        n = len(t)
        f = self.faults
        corrupted = np.zeros(n, np.int16)
        dropped = np.zeros(n, np.int16)
        if f.corrupt_byte_rate > 0 or f.drop_byte_rate > 0:
            raw = raw.copy()
            hit = self._rng_hit.random(raw.size) < f.corrupt_byte_rate
            flip = 1 + (self._rng_xor.random(raw.size) * 255).astype(np.uint8)  # 1..255: never a no-op
            raw[hit] ^= flip[hit]
            lost = self._rng_drop.random(raw.size) < f.drop_byte_rate
            corrupted = hit.reshape(n, PACKET_LEN).sum(1).astype(np.int16)
            dropped = lost.reshape(n, PACKET_LEN).sum(1).astype(np.int16)
            raw = raw[~lost]
        if self._link is None:
            self.truth.packets.append(t, words[:, 7], corrupted, dropped)
            self._out += raw.tobytes()
            return
        if arrive_s is None:
            k = np.rint((np.asarray(t) - self.truth.t_power_on_s) * self.output_rate_hz)
            arrive = self._link.stream(k.astype(np.int64))
        else:
            arrive = np.full(n, arrive_s)
        self.truth.packets.append(t, words[:, 7], corrupted, dropped, arrive)
        ends = np.cumsum(PACKET_LEN - dropped)            # each packet's bytes, drops removed
        cut = np.flatnonzero(np.diff(arrive)) + 1          # where the delivery changes
        data = raw.tobytes()
        start = 0
        for a, b in zip(np.concatenate(([0], cut)), np.concatenate((cut, [n]))):
            stop = int(ends[b - 1])
            self._send(data[start:stop], float(arrive[a]))
            start = stop
