"""Crossbow IMU400CD driver: one ASCII byte per command, 18-byte data packets (imu400_codec).

| command            | send | reply                                             |
|--------------------|------|---------------------------------------------------|
| ping / reset       | R    | H                                                 |
| voltage mode       | r    | R                                                 |
| scaled mode        | c    | C                                                 |
| polled mode        | P    | (none)                                            |
| continuous mode    | C    | packets at the native rate until G                |
| get one packet     | G    | one packet (polled); stops continuous output      |
| serial number      | S    | 0xFF, uint32 big-endian, checksum of the 4 bytes  |
| firmware version   | v    | 0xFF, ASCII text, checksum of the text (unconfirmed) |
| autobaud           | b    | B; then switch the host baud rate, send a -> A    |

`port` is a device path or any pyserial URL (serial.serial_for_url): the simulator's pty, a
socket://, rfc2217:// or loop:// address. Replies to commands are waited for in wall seconds (the
unit answers at once); the stream's cadence, link timeouts and receive times are `clock` time, so
the same code runs on the bench and, in virtual time, against the simulators. Every byte written
and read is told to the clock (`note_io`), which in virtual time keeps the simulated world from
moving on while bytes are in flight.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np
import serial

from labkit.core.errors import ImuError, ImuTimeout, LinkLost
from labkit.instruments.protocols import (CounterSpec, ImuChunk, ImuIdentity, ImuSamples, PollSends,
                                         SerialPort, StreamStats)
from labkit.instruments.serial_stream import SerialStream
from labkit.core.clock import RealClock, wake_event
from labkit.instruments.imu400_codec import (COMMANDS, PACKET_LEN, REPLIES, ImuUnit, StreamDecoder,
                                             decode_buffer, warm_up)

SERIAL_REPLY_LEN = 6
STREAM_MODES = ("continuous", "polled")
_READ_POLL_S = 0.02          # reader wake-up while waiting for bytes
_DRAIN_MAX_S = 2.0           # give up draining a unit that keeps talking after G
NATIVE_RATE_HZ = 133.0       # the unit's continuous rate (data sheet), unless the station says


def _show(b: bytes) -> str:
    return repr(b.decode("latin-1"))


class Imu400(SerialStream):
    LINK = "imu"                     # the link's name to the clock

    def __init__(self, port: str, *, unit: ImuUnit = ImuUnit(), baudrate: int = 38400,
                 bytesize: int = 8, parity: str = "N", stopbits: float = 1, timeout_s: float = 1.0,
                 link_timeout_s: float = 1.0, clock=None, quiet_s: float = 0.1,
                 version_lead: int | None = 0xFF, version_checksum: bool = True,
                 serial_factory=None, native_rate_hz: float = NATIVE_RATE_HZ):
        self.port, self.unit = str(port), unit
        self.baudrate, self.bytesize, self.parity, self.stopbits = baudrate, bytesize, parity, stopbits
        self.timeout_s, self.link_timeout_s, self.quiet_s = timeout_s, link_timeout_s, quiet_s
        self.version_lead, self.version_checksum = version_lead, version_checksum  # unconfirmed
        self.clock = clock if clock is not None else RealClock()
        self.native_rate_hz = float(native_rate_hz)
        # serial.serial_for_url unless a test scripts the port (labkit.testing)
        self.serial_factory = serial_factory or serial.serial_for_url
        self.stats = StreamStats()
        self.error: Exception | None = None
        self.stream_mode: str | None = None
        self.output_mode = "scaled"          # what set_scaled / set_voltage last selected
        self._ser: SerialPort | None = None
        self._streaming = False
        self._threads: list[threading.Thread] = []
        self._stop_poll = wake_event(self.clock)
        self._stop_read = threading.Event()
        self._draining = threading.Event()
        self._reader_done = wake_event(self.clock)
        # Set with _draining or _stop_read: the reader, blocked in a read, is busy from that
        # instant, so virtual time cannot move on before it has seen the change.
        self._reader_kick = wake_event(self.clock)
        self._drain_start: float | None = None
        # Polled: each G's send instant, kept until the reader hands it on with a read
        self._poll_lock = threading.Lock()
        self._sent: list[tuple[float, float]] = []    # (send instant, write duration), pending
        self._sent_first = 0                           # G number of _sent[0] in the stream
        self._stream_no = 0

    def poll_delay(self) -> tuple[float, float, str]:
        """(delay, 1 sigma, where from) of a polled reply's sample after its G's send instant:
        the units entry's poll_delay_s / poll_delay_sigma_s, else the newest of the unit's
        native-rate samples at the G (age uniform over one native interval: labkit's
        assumption, the reference documents no response time)."""
        period = 1.0 / self.native_rate_hz
        d, sd = getattr(self.unit, "poll_delay_s", None), getattr(self.unit, "poll_delay_sigma_s", None)
        assumed = (f"assumed: the newest of the {self.native_rate_hz:g} Hz samples at the G "
                   "(undocumented)")
        source = "units entry" if d is not None else assumed
        if sd is not None and d is None:
            source = f"{assumed}; sigma from the units entry"
        return (-0.5 * period if d is None else float(d),
                period / 12 ** 0.5 if sd is None else float(sd), source)

    # ---------------------------------------------------------------- port
    def open(self) -> None:
        if self._ser is not None:
            return
        try:
            ser = self.serial_factory(self.port, do_not_open=True, baudrate=self.baudrate,
                                        bytesize=self.bytesize, parity=self.parity,
                                        stopbits=self.stopbits, timeout=self.timeout_s,
                                        write_timeout=self.timeout_s)
            ser.open()
        except (serial.SerialException, ValueError, OSError) as e:
            raise ImuError(f"{self.port}: cannot open serial port ({e})") from e
        self._ser = ser
        if not getattr(self.clock, "virtual", False):
            warm_up()       # the compiled kernel, before any stream (virtual time can wait for it)
        if self._drain(max_s=3 * self.quiet_s):   # a unit left streaming: G stops it
            self._write(COMMANDS["get"])
            self._drain()

    # ---------------------------------------------------------------- commands
    def ping(self) -> None:
        self._exchange("ping", 1, REPLIES["ping"])

    def set_scaled(self) -> None:
        self._exchange("scaled", 1, REPLIES["scaled"])
        self.output_mode = "scaled"

    def set_voltage(self) -> None:
        self._exchange("voltage", 1, REPLIES["voltage"])
        self.output_mode = "voltage"

    def set_polled(self) -> None:
        self._idle()
        self._write(COMMANDS["polled"])
        self._drain()                        # no reply; swallow a stream that was running

    def autobaud(self, baudrate: int) -> None:
        self._exchange("autobaud", 1, REPLIES["autobaud"])
        ser = self._port()
        try:
            ser.baudrate = baudrate
        except (ValueError, serial.SerialException) as e:
            raise ImuError(f"{self.port}: cannot switch to {baudrate} baud ({e})") from e
        self.baudrate = baudrate
        self._exchange("autobaud_confirm", 1, REPLIES["autobaud_confirm"])

    def read_serial(self) -> int:
        r = self._exchange("serial", SERIAL_REPLY_LEN, None,
                           "6 bytes: 0xFF, serial number, checksum")
        if r[0] != 0xFF or (sum(r[1:5]) & 0xFF) != r[5]:
            raise ImuError(f"{self.port}: reply to 'S' failed its header/checksum check: {r.hex(' ')}")
        return int.from_bytes(r[1:5], "big")

    def read_firmware(self) -> str:
        r = self._exchange("version", 1, None, "a version string", read_until_quiet=True)
        body = r
        if self.version_lead is not None:
            if r[0] != self.version_lead:
                raise ImuError(f"{self.port}: reply to 'v' does not start with "
                               f"0x{self.version_lead:02X}: {r.hex(' ')}")
            body = r[1:]
        if self.version_checksum:
            if len(body) < 2 or (sum(body[:-1]) & 0xFF) != body[-1]:
                raise ImuError(f"{self.port}: reply to 'v' failed its checksum: {r.hex(' ')}")
            body = body[:-1]
        return body.decode("ascii", errors="replace").strip()

    def identify(self) -> ImuIdentity:
        return ImuIdentity(serial=self.read_serial(), firmware=self.read_firmware())

    def get_packet_counts(self) -> np.ndarray:
        """One polled packet as its (1, 8) raw words, in either output mode."""
        return self._get().counts

    def get_packet(self) -> ImuSamples:
        """One polled packet in engineering units (scaled mode)."""
        if self.output_mode != "scaled":
            raise ImuError(f"{self.port}: the unit is in voltage mode; call set_scaled() or use "
                           "get_packet_counts() with volts_from_counts()")
        return self._get().samples

    def _get(self):
        r = self._exchange("get", PACKET_LEN, None, "an 18-byte data packet")
        res = decode_buffer(r, self.unit, final=True)
        if res.stats.good_packets != 1:
            raise ImuError(f"{self.port}: reply to 'G' is not a valid packet "
                           f"(header or checksum): {r.hex(' ')}")
        return res

    # ---------------------------------------------------------------- streaming
    def start_stream(self, on_chunk: Callable[[ImuChunk], None], mode: str = "continuous",
                     rate_hz: float | None = None,
                     on_error: Callable[[Exception], None] | None = None) -> None:
        self._idle()
        if mode not in STREAM_MODES:
            raise ImuError(f"{self.port}: unknown stream mode {mode!r} (use 'continuous' or 'polled')")
        poll_period_s: float | None = None
        if mode == "polled":
            if rate_hz is None or not rate_hz > 0:
                raise ImuError(f"{self.port}: polled streaming needs rate_hz > 0, got {rate_hz!r}")
            poll_period_s = 1.0 / rate_hz
        if self.output_mode != "scaled":
            raise ImuError(f"{self.port}: streams decode scaled packets; call set_scaled() first")
        self.error = None
        self._on_chunk, self._on_error = on_chunk, on_error
        self._decoder = StreamDecoder(self.unit)
        self.stats = self._decoder.stats
        self._drain_start = None
        for ev in (self._stop_poll, self._stop_read, self._draining, self._reader_done,
                   self._reader_kick):
            ev.clear()
        self.stream_mode = mode
        with self._poll_lock:
            self._sent, self._sent_first = [], 0
            self._stream_no += 1
        # Polled: silence between slow polls is not a lost link, a poll that draws not one byte
        # is. Timing the first unanswered G notices a silent unit within link_timeout_s of it,
        # however slowly we poll (a dropped byte still leaves the rest of the reply).
        self._unanswered_since: float | None = None
        self._discard_input()
        self._port().timeout = _READ_POLL_S
        self._write(COMMANDS["continuous" if mode == "continuous" else "polled"])
        self._streaming = True
        reader = self.clock.participant("imu400-reader")
        self._threads = [threading.Thread(target=self._reader, args=(reader,),
                                          name="imu400-reader", daemon=True)]
        if poll_period_s is not None:
            poller = self.clock.participant("imu400-poller")
            self._threads.append(threading.Thread(target=self._poller, args=(poller, poll_period_s),
                                                  name="imu400-poller", daemon=True))
        for t in self._threads:
            t.start()

    def stop_stream(self) -> None:
        """Stop the stream (G ends continuous output), drain what is in flight, join threads."""
        if not self._streaming:
            return
        self._stop_poll.set()
        for t in self._threads[1:]:
            t.join(timeout=5)
        if self.error is None and self.stream_mode == "continuous":
            try:
                self._send(COMMANDS["get"])
            except Exception as e:
                self._lose(f"write failed ({e})")
        self._drain_start = self.clock.now()
        self._draining.set()                 # reader ends after quiet_s of clock time without bytes
        if self.error is not None:
            self._stop_read.set()
        self._reader_kick.set()
        self.clock.wait(self._reader_done, _DRAIN_MAX_S + 1.0)
        self._stop_read.set()
        self._reader_kick.set()
        self._threads[0].join(timeout=5)
        self._threads = []
        self._streaming = False
        try:
            self._port().timeout = self.timeout_s
        except (serial.SerialException, OSError):
            pass                             # the port is gone; self.error says why
        tail = self._decoder.flush()         # the stream has ended: decide the pending bytes
        # (a lost link keeps what came before it: a polled reply the framing held back waits
        # for the next reply, which never comes)
        if len(tail) and (self.error is None or isinstance(self.error, LinkLost)):
            self._deliver(ImuChunk(b"", tail, self.clock.now(), time.time(),
                                   self._decoder.last_offsets.copy(), self._decoder.fed_bytes,
                                   self.stream_mode, self._counter_spec(), self._take_sends()))

    def _send_poll(self) -> None:
        """One G, its send instant kept before it is written (so no reply can be read before
        its G is known) and how long the write took once it returns (how exactly that instant
        is known; NaN if the reader handed the G on meanwhile)."""
        clock = self.clock
        with self._poll_lock:
            t_a = clock.now()
            self._sent.append((t_a, math.nan))
            number, stream = self._sent_first + len(self._sent) - 1, self._stream_no
        self._send(COMMANDS["get"])
        t_b = clock.now()
        with self._poll_lock:
            i = number - self._sent_first
            if stream == self._stream_no and 0 <= i < len(self._sent):
                self._sent[i] = (t_a, t_b - t_a)

    def _take_sends(self) -> PollSends | None:
        """The G's sent since the last read was handed on (polled streams; None otherwise)."""
        if self.stream_mode != "polled":
            return None
        with self._poll_lock:
            sent, first = self._sent, self._sent_first
            self._sent, self._sent_first = [], first + len(sent)
            stream = self._stream_no
        d, sd, source = self.poll_delay()
        arr = np.array(sent, float).reshape(-1, 2)
        return PollSends(stream, first, arr[:, 0], arr[:, 1], d, sd, source)

    def _counter_spec(self) -> CounterSpec:
        return CounterSpec(getattr(self.unit, "counter_rollover", 1 << 16),
                           getattr(self.unit, "counter_tick_s", None))

    # ---------------------------------------------------------------- threads
    def _reader(self, part):
        ser, clock = self._ser, self.clock
        with part:
            try:
                self._read_loop(ser, clock)
            finally:
                self._reader_done.set()

    def _read_loop(self, ser, clock):
        last_rx = clock.now()
        kick = self._reader_kick
        while True:
            kick.clear()                     # then look: a change after this sets it again
            if self._stop_read.is_set():
                return
            # The one instant this wait may last until, compared as computed: in virtual time
            # the clock stops exactly there.
            draining = self._draining.is_set()
            watch = True
            if draining:
                # Quiet for quiet_s since the drain began or the last byte (a silence watch),
                # but never past the cap, which holds whatever the line does.
                start = self._drain_start if self._drain_start is not None else last_rx
                quiet_at = max(last_rx, start) + self.quiet_s
                cap = start + _DRAIN_MAX_S
                deadline, watch = (quiet_at, True) if quiet_at <= cap else (cap, False)
            elif self.stream_mode == "continuous":
                deadline = last_rx + self.link_timeout_s
            else:
                deadline = None              # polled: the poller times each unanswered G
            try:
                data, silent = self._read_available(ser, deadline, kick, watch=watch)
            except Exception as e:           # pyserial raises on a closed or vanished port
                self._lose(f"port error ({e})")
                return
            # Told only now, busy again: in virtual time the clock must not move on between
            # these bytes arriving and their being stamped and handed on.
            now, t_utc = clock.now(), time.time()
            if data:
                clock.note_io(self.LINK, rx=len(data))
                last_rx = now
                self._unanswered_since = None
                samples = self._decoder.feed(data)
                if not self._deliver(ImuChunk(data, samples, now, t_utc,
                                              self._decoder.last_offsets.copy(),
                                              self._decoder.fed_bytes, self.stream_mode,
                                              self._counter_spec(), self._take_sends())):
                    return
                continue
            if not silent:
                continue
            if not self._draining.is_set():
                self._lose(f"no data for {self.link_timeout_s:g} s while streaming")
            return

    def _poller(self, part, period_s: float):
        """G every period; a G that draws not one byte within link_timeout_s is a lost link,
        noticed at that instant however slowly we poll (a dropped byte still leaves the rest of
        the reply, which clears it)."""
        clock = self.clock
        with part:
            next_t = clock.now()
            while not self._stop_poll.is_set() and self.error is None:
                now = clock.now()
                since = self._unanswered_since
                if since is not None and now >= since + self.link_timeout_s:
                    self._lose(f"no reply to 'G' within {self.link_timeout_s:g} s")
                    return
                if now >= next_t:
                    try:
                        if self._unanswered_since is None:   # before the write: a fast reply
                            self._unanswered_since = now     # clears it
                        self._send_poll()
                    except Exception as e:
                        self._lose(f"write failed ({e})")
                        return
                    next_t += period_s
                    if next_t < now - 1.0:       # far behind (machine busy): cadence from now
                        next_t = now
                since = self._unanswered_since
                wake_at = next_t if since is None else min(next_t, since + self.link_timeout_s)
                clock.wait(self._stop_poll, max(wake_at - clock.now(), 0.0))

    def _stop_threads(self) -> None:
        self._stop_poll.set()

    # ---------------------------------------------------------------- plumbing
    def _port(self) -> SerialPort:
        if self._ser is None:
            raise ImuError(f"{self.port}: port is not open (call open() first)")
        return self._ser

    def _idle(self):
        self._port()
        if self._streaming:
            raise ImuError(f"{self.port}: streaming; call stop_stream() first")

    def _send(self, data: bytes) -> None:
        self.clock.note_io(self.LINK, tx=len(data))
        self._port().write(data)

    def _recv(self, n: int) -> bytes:
        data = self._port().read(n)
        if data:
            self.clock.note_io(self.LINK, rx=len(data))
        return data

    def _recv_by(self, n: int, deadline_s: float) -> bytes:
        """Up to n bytes, waiting until clock time deadline_s for the first. In virtual time the
        wait is the clock's (the simulators' pace, not the machine's, decides whether a reply
        is late); otherwise the port's own timeout, in wall seconds."""
        clock, ser = self.clock, self._port()
        if getattr(clock, "lockstep", False):
            ser.timeout = _READ_POLL_S
            while clock.now() < deadline_s:
                with clock.waiting(deadline_s):
                    data = ser.read(n)
                if data:                     # counted once busy again, as the reader does
                    clock.note_io(self.LINK, rx=len(data))
                    return data
            return b""
        left = (deadline_s - clock.now()) / (clock.speed or 1.0)
        if left <= 0:
            return b""
        ser.timeout = left
        return self._recv(n)

    def _discard_input(self) -> int:
        """Drop what the port holds (counted: in virtual time those bytes were delivered)."""
        n = self._port().in_waiting
        return len(self._recv(n)) if n else 0

    def _write(self, cmd: bytes):
        try:
            self._send(cmd)
        except (serial.SerialException, OSError) as e:
            raise ImuError(f"{self.port}: cannot send {_show(cmd)} ({e})") from e

    def _drain(self, max_s: float = _DRAIN_MAX_S) -> int:
        """Read and discard until the line is quiet for quiet_s; returns the bytes discarded."""
        if getattr(self.clock, "lockstep", False):
            return self._drain_virtual(max_s)
        n, quiet_since, ser = 0, time.monotonic(), self._port()
        end = quiet_since + max_s
        ser.timeout = self.quiet_s / 4
        try:
            while time.monotonic() < end:
                data = self._recv(ser.in_waiting or 1)
                if data:
                    n += len(data)
                    quiet_since = time.monotonic()
                elif time.monotonic() - quiet_since >= self.quiet_s:
                    break
        except (serial.SerialException, OSError) as e:
            raise ImuError(f"{self.port}: read failed ({e})") from e
        finally:
            ser.timeout = self.timeout_s
        return n

    def _drain_virtual(self, max_s: float) -> int:
        clock, n, ser = self.clock, 0, self._port()
        quiet_since = clock.now()
        end = quiet_since + max_s
        try:
            while clock.now() < end:
                data = self._recv_by(ser.in_waiting or 1, min(quiet_since + self.quiet_s, end))
                if data:
                    n += len(data)
                    quiet_since = clock.now()
                elif clock.now() >= quiet_since + self.quiet_s:
                    break
        except (serial.SerialException, OSError) as e:
            raise ImuError(f"{self.port}: read failed ({e})") from e
        finally:
            ser.timeout = self.timeout_s
        return n

    def _exchange(self, name: str, n_reply: int, expect: bytes | None, expected: str | None = None,
                  read_until_quiet: bool = False) -> bytes:
        """Send one command and wait up to timeout_s for its documented reply."""
        self._idle()
        cmd = COMMANDS[name]
        expected = expected or (_show(expect) if expect is not None else "a reply")
        ser = self._port()
        try:
            self._discard_input()
            self._write(cmd)
            buf = bytearray()
            deadline = self.clock.now() + self.timeout_s
            while len(buf) < n_reply:
                more = self._recv_by(n_reply - len(buf), deadline)
                if not more:
                    break
                buf += more
            if read_until_quiet and buf:
                while True:
                    more = self._recv_by(ser.in_waiting or 1, self.clock.now() + self.quiet_s)
                    if not more:
                        break
                    buf += more
        except (serial.SerialException, OSError) as e:
            raise ImuError(f"{self.port}: read failed after {_show(cmd)} ({e})") from e
        finally:
            if self._ser is not None:
                ser.timeout = self.timeout_s
        reply = bytes(buf)
        if len(reply) < n_reply:
            got = f"; got {len(reply)} of {n_reply} bytes: {reply.hex(' ')}" if reply else ""
            raise ImuTimeout(f"{self.port}: no reply to {_show(cmd)} (expected {expected}) "
                             f"within {self.timeout_s} s{got}")
        if expect is not None and reply != expect:
            raise ImuError(f"{self.port}: unexpected reply to {_show(cmd)}: got {reply!r} "
                           f"(expected {expected})")
        return reply
