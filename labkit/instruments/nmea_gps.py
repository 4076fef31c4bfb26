"""Any NMEA 0183 GPS receiver (driver kind `nmea`): it talks, labkit listens.

The receiver sends GGA (fix quality, satellites, HDOP, altitude), GSA (mode, PDOP/HDOP/VDOP),
RMC and/or VTG (course, speed) and optionally ZDA (date) once per epoch; there is no standard
command to configure it, so `configure()` only states what to expect. One fix is assembled per
epoch (labkit.instruments.gps_fix). Every line's checksum is verified: a bad line is counted and
kept raw, never decoded; garbage between lines is kept and skipped.

`port` is a device path or any pyserial URL (serial.serial_for_url), like the IMU driver's.
Everything is `clock` time, as in the IMU driver: host receive times are `clock.now()` at the
read, the link timeout and the wait for a reply are clock seconds (on the bench, wall seconds;
against the simulators in virtual time, the simulators' pace decides whether an answer is late,
not the machine's load). The reader is a clock participant blocked in its read inside
`clock.waiting(deadline)`; every byte written and read is told to the clock (`note_io("gps")`):
tx before the write, rx after the read, once busy again.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

import serial

from labkit.core.clock import RealClock, wake_event
from labkit.core.errors import GpsError, GpsTimeout
from labkit.instruments.gps_fix import Epoch, EpochAssembler
from labkit.instruments.nmea_codec import FIX_KINDS, VERTICAL_UNITS, LineFramer, parse_line
from labkit.instruments.protocols import GpsChunk, GpsIdentity, GpsLine, GpsStats, SerialPort
from labkit.instruments.serial_stream import SerialStream

_READ_POLL_S = 0.02              # reader wake-up while waiting for bytes


class NmeaGps(SerialStream):
    LINK = "gps"               # the link's name to the clock
    kind = "nmea"

    # When each epoch's first line left the receiver, relative to its arrival (a
    # gps_receivers.LineDelay, resolved for the port by receiver_for; None: not known).
    line_delay: object = None

    def __init__(self, port: str, *, baudrate: int = 9600, bytesize: int = 8, parity: str = "N",
                 stopbits: float = 1, timeout_s: float = 1.0, link_timeout_s: float | None = None,
                 period_s: float = 1.0, messages: Sequence[str] = ("GGA", "GSA", "RMC"),
                 vertical_velocity_unit: str = "dm/s", listen_s: float = 3.0, clock=None,
                 serial_factory=None):
        if vertical_velocity_unit not in VERTICAL_UNITS:
            raise GpsError(f"{port}: vertical velocity unit must be one of "
                           f"{sorted(VERTICAL_UNITS)}, got {vertical_velocity_unit!r}")
        self.port = str(port)
        self.baudrate, self.bytesize, self.parity, self.stopbits = baudrate, bytesize, parity, stopbits
        self.timeout_s, self.link_timeout_s, self.listen_s = timeout_s, link_timeout_s, listen_s
        self.vertical_velocity_unit = vertical_velocity_unit
        self.clock = clock if clock is not None else RealClock()
        self.serial_factory = serial_factory or serial.serial_for_url
        self.period_s = float(period_s)
        self.messages = self._check_messages(messages)
        self.stats = GpsStats()
        self.error: Exception | None = None
        self._ser: SerialPort | None = None
        self._streaming = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # Set with _stop: the reader, blocked in a read, is busy from that instant, so virtual
        # time cannot move on before it has seen the stop.
        self._kick = wake_event(self.clock)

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
            raise GpsError(f"{self.port}: cannot open serial port ({e})") from e
        self._ser = ser

    # ---------------------------------------------------------------- contract
    def identify(self) -> GpsIdentity:
        """Listen for up to listen_s: the talker ids and sentence kinds heard are all an NMEA
        receiver tells without a vendor command."""
        seen = self._listen(self.listen_s, until=lambda kinds: len(kinds) >= 3)
        if not seen:
            raise GpsTimeout(f"{self.port}: no NMEA sentence with a good checksum within "
                             f"{self.listen_s:g} s (wrong port or line settings?)")
        talkers = sorted({raw[1:3].decode("ascii", "replace") for raw, k in seen
                          if not raw.startswith(b"$P")})
        kinds = sorted({k for _, k in seen})
        return GpsIdentity(self.kind, model="NMEA 0183 receiver", firmware="",
                           details={"talkers": talkers, "sentences": kinds})

    def configure(self, period_s: float, messages: Sequence[str]) -> None:
        """Expect `messages` every `period_s` (set them on the receiver by its own means)."""
        if not period_s > 0:
            raise GpsError(f"{self.port}: output period must be > 0 s, got {period_s!r}")
        self.period_s, self.messages = float(period_s), self._check_messages(messages)

    def start_stream(self, on_chunk: Callable[[GpsChunk], None],
                     on_error: Callable[[Exception], None] | None = None) -> None:
        self._idle()
        self.error = None
        self._on_chunk, self._on_error = on_chunk, on_error
        self.stats = GpsStats()
        self._framer = LineFramer()
        self._assembler = EpochAssembler(self.messages, self.vertical_velocity_unit)
        self._n_lines = 0
        self._stop.clear()
        self._kick.clear()
        self._port().timeout = _READ_POLL_S
        self._streaming = True
        part = self.clock.participant(f"{self.kind}-gps-reader")
        self._thread = thread = threading.Thread(target=self._reader, args=(part,),
                                                 name=f"{self.kind}-gps-reader", daemon=True)
        thread.start()

    def stop_stream(self) -> None:
        """Stop reading; the line in progress and the open epoch are decided and delivered."""
        if not self._streaming:
            return
        self._stop.set()
        self._kick.set()
        if self._thread is not None:         # set with _streaming by start_stream
            self._thread.join(timeout=5)
        self._thread = None
        self._streaming = False
        try:
            self._port().timeout = self.timeout_s
        except (serial.SerialException, OSError):
            pass                             # the port is gone; self.error says why
        t_s, t_utc = self.clock.now(), time.time()
        lines, epochs = self._decide(self._framer.flush(), t_s)
        epochs += self._count_epochs(self._assembler.flush())
        if (lines or epochs) and self.error is None:
            self._deliver(GpsChunk(b"", lines, epochs, t_s, t_utc))

    @property
    def effective_link_timeout_s(self) -> float:
        """No byte for this long while streaming is a lost link: three periods, at least 2 s."""
        if self.link_timeout_s is not None:
            return self.link_timeout_s
        return max(3.0 * self.period_s, 2.0)

    # ---------------------------------------------------------------- decoding
    def _decide(self, pieces, t_s: float) -> tuple[list[GpsLine], list[Epoch]]:
        lines, epochs = [], []
        for p in pieces:
            if p.kind == "garbage":
                self.stats.skipped_bytes += len(p.raw)
                lines.append(GpsLine(p.raw, "garbage"))
            elif p.kind == "partial":
                self.stats.bad_lines += 1
                lines.append(GpsLine(p.raw, "partial"))
            else:
                s = parse_line(p.raw)
                status = s.status
                if s.good and s.kind in FIX_KINDS:
                    try:
                        epochs += self._assembler.feed(s, t_s, self._n_lines + len(lines))
                    except (ValueError, IndexError):
                        status = "malformed"     # the checksum held but a field does not read
                if status == "good":
                    self.stats.good_lines += 1
                else:
                    self.stats.bad_lines += 1
                lines.append(GpsLine(p.raw, status, s.kind if status == "good" else ""))
        self._n_lines += len(lines)
        return lines, self._count_epochs(epochs)

    def _count_epochs(self, epochs: list[Epoch]) -> list[Epoch]:
        for e in epochs:
            if e.fix.has_fix:
                self.stats.fixes += 1
            else:
                self.stats.no_fix += 1
        return epochs

    # ---------------------------------------------------------------- threads
    def _reader(self, part):
        with part:
            self._read_loop(self._ser, self.clock)

    def _read_loop(self, ser, clock):
        last_rx = clock.now()
        kick = self._kick
        while True:
            kick.clear()                     # then look: a stop after this sets it again
            if self._stop.is_set():
                return
            # The one instant this wait may last until, compared as computed: in virtual time
            # the clock stops exactly there.
            deadline = last_rx + self.effective_link_timeout_s
            try:
                data, silent = self._read_available(ser, deadline, kick)
            except Exception as e:           # pyserial raises on a closed or vanished port
                self._lose(f"port error ({e})")
                return
            # Told only now, busy again: in virtual time the clock must not move on between
            # these bytes arriving and their being stamped and handed on.
            now, t_utc = clock.now(), time.time()
            if data:
                clock.note_io(self.LINK, rx=len(data))
                last_rx = now
                lines, epochs = self._decide(self._framer.feed(data), now)
                if not self._deliver(GpsChunk(data, lines, epochs, now, t_utc)):
                    return
            elif silent and not self._stop.is_set():
                self._lose(f"no data for {self.effective_link_timeout_s:g} s while streaming")
                return

    # ---------------------------------------------------------------- plumbing
    def _check_messages(self, messages) -> tuple:
        msgs = tuple(str(m).upper() for m in messages)
        unknown = [m for m in msgs if m not in FIX_KINDS]
        if unknown or not msgs:
            raise GpsError(f"{self.port}: messages must be some of {list(FIX_KINDS)}, got "
                           f"{list(messages)!r}")
        return msgs

    def _port(self) -> SerialPort:
        if self._ser is None:
            raise GpsError(f"{self.port}: port is not open (call open() first)")
        return self._ser

    def _idle(self):
        self._port()
        if self._streaming:
            raise GpsError(f"{self.port}: streaming; call stop_stream() first")

    def _write(self, data: bytes) -> None:
        try:
            self.clock.note_io(self.LINK, tx=len(data))
            self._port().write(data)
        except (serial.SerialException, OSError) as e:
            raise GpsError(f"{self.port}: cannot send {data!r} ({e})") from e

    def _discard_input(self) -> int:
        """Drop what the port holds, counted: in virtual time those bytes were delivered."""
        ser = self._port()
        n = ser.in_waiting
        data = ser.read(n) if n else b""
        if data:
            self.clock.note_io(self.LINK, rx=len(data))
        return len(data)

    def _reply_deadline(self, wait_s: float) -> float:
        """The clock time until which a reply or a listen is waited for."""
        return self.clock.now() + wait_s

    def _recv_by(self, deadline_s: float, wall_end: float) -> bytes:
        """What the port holds (at least a byte), waiting until clock time deadline_s for the
        first. In virtual time the wait is the clock's; otherwise wall time, ending at wall_end
        (time.monotonic), whatever the clock does."""
        ser, clock = self._port(), self.clock
        if getattr(clock, "lockstep", False):
            ser.timeout = _READ_POLL_S
            while clock.now() < deadline_s:
                with clock.waiting(deadline_s):
                    data = ser.read(ser.in_waiting or 1)
                    if data and ser.in_waiting:
                        data += ser.read(ser.in_waiting)
                if data:                     # counted once busy again, as the reader does
                    clock.note_io(self.LINK, rx=len(data))
                    return data
            return b""
        left = wall_end - time.monotonic()
        if left <= 0:
            return b""
        ser.timeout = min(left, 0.1)
        data = ser.read(ser.in_waiting or 1)
        if data:
            clock.note_io(self.LINK, rx=len(data))
        return data

    def _lines_until(self, wait_s: float, accept):
        """Read good sentences for up to wait_s (clock seconds) until accept(sentence) is true;
        returns that sentence or None. Bytes a receiver streams meanwhile are read past."""
        framer = LineFramer()
        deadline = self._reply_deadline(wait_s)
        speed = self.clock.speed or 1.0
        wall_end = time.monotonic() + wait_s / speed
        while True:
            data = self._recv_by(deadline, wall_end)
            if not data:
                return None
            for p in framer.feed(data):
                if p.kind != "line":
                    continue
                s = parse_line(p.raw)
                if s.good and accept(s):
                    return s

    def _listen(self, max_s: float, until=None, want=None):
        """Read good lines for up to max_s seconds. Returns [(raw, kind)] of good lines;
        stops early when want(sentence) is true (returns that one last) or until(kinds)."""
        self._idle()
        seen, kinds = [], set()

        def accept(s) -> bool:
            seen.append((s.raw, s.kind))
            kinds.add(s.kind)
            return bool((want is not None and want(s)) or (until is not None and until(kinds)))
        try:
            self._lines_until(max_s, accept)
            return seen
        except (serial.SerialException, OSError) as e:
            raise GpsError(f"{self.port}: read failed ({e})") from e
        finally:
            if self._ser is not None:
                self._ser.timeout = self.timeout_s
