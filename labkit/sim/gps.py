"""Ashtech Z-12 emulator on a pseudo-terminal: $PASHS / $PASHQ commands in, $PASHR,POS and the
NMEA set (GGA, GSA, RMC, VTG, ZDA) out, every line with its checksum and CR LF.

Epochs fall on the receiver's UTC clock at whole multiples of the output period (NME,PER; 0.5 s
is 2 Hz). The receiver's UTC at world time t is start_utc + t + clock_offset_s: clock_offset_s is
how far the receiver's time runs ahead of the world (and so of a host on the world clock). Each
epoch's report is `source.fix_at(t_epoch)`, sent latency_s after the epoch. A no-fix epoch sends
POS with empty position fields and GGA quality 0. Timing goes through `self.world.clock` only.

In virtual time (`hub` given) the receiver is driven by the lockstep hub exactly as the IMU
simulator is: it declares each epoch's instant to the hub (`set_event`), which stops time there
and calls `advance_to`, so the epoch's lines leave at that instant; the serving loop only answers
commands, at the hub's time; every byte in and out is counted (`note_sim_io("gps", ...)`).
Without a hub the serving loop polls the (wall-based) world clock every loop_period_s.
"""
from __future__ import annotations

import errno
import math
import os
import select
import threading
import tty
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np

from labkit.core.gpstime import gps_seconds_at, utc_parts
from labkit.core.simulated import SIMULATOR_MARK
from labkit.instruments import nmea_codec as C
from labkit.sim.gps_truth import GpsFixTruth, GpsTruthSource, StaticAntenna

PORT_LETTERS = ("A", "B", "C", "D")
OUTPUT_ORDER = ("POS", "GGA", "GSA", "RMC", "VTG", "ZDA")
_MAX_PENDING_BYTES = 1 << 20       # a host that stops reading loses the oldest bytes
_MAX_COMMAND_BYTES = 256


@dataclass(frozen=True)
class GpsFaults:
    corrupt_line_rate: float = 0.0       # probability that a sent line has one byte altered
    garbage_rate: float = 0.0            # probability that noise bytes precede a line
    link_loss_at_s: float | None = None  # world time from which the receiver goes silent


@dataclass(frozen=True)
class SentLine:
    """Truth for tests: what went out, for which epoch."""

    t_s: float                           # world time it was written
    t_epoch_s: float                     # world time of its epoch (NaN: a reply)
    raw: bytes
    corrupted: bool = False


@dataclass
class GpsSimState:
    period_s: float
    messages: dict = field(default_factory=dict)     # port letter -> set of enabled messages


class GpsSimulator:
    def __init__(self, world, source: GpsTruthSource | None = None, *,
                 start_utc: datetime | None = None, clock_offset_s: float = 0.0,
                 period_s: float = 1.0, messages=("POS",), port_letter: str = "A",
                 firmware: str = "ZX02", vertical_velocity_unit: str = "dm/s",
                 geoid_sep_m: float = 0.0, latency_s: float = 0.0, rid_reply: bool = True,
                 talker: str = "GP", faults: GpsFaults = GpsFaults(), seed: int = 0,
                 loop_period_s: float = 0.005, hub=None):
        if port_letter not in PORT_LETTERS:
            raise ValueError(f"port letter must be one of {PORT_LETTERS}, got {port_letter!r}")
        if len(firmware) != 4:
            raise ValueError(f"the Z-12 firmware field is 4 characters, got {firmware!r}")
        self.world = world
        site = getattr(world, "site", None)
        self.source = source or (StaticAntenna(site.latitude_deg, site.longitude_deg, site.height_m)
                                 if site is not None else StaticAntenna())
        self.start_utc = start_utc
        self.clock_offset_s, self.latency_s = float(clock_offset_s), float(latency_s)
        self.port_letter, self.firmware, self.talker = port_letter, firmware, talker
        self.vertical_velocity_unit, self.geoid_sep_m = vertical_velocity_unit, geoid_sep_m
        self.rid_reply, self.faults, self.loop_period_s = rid_reply, faults, loop_period_s
        self.state = GpsSimState(float(period_s), {p: set() for p in PORT_LETTERS})
        self.state.messages[port_letter] = set(m.upper() for m in messages)
        self._rng = np.random.default_rng(seed)
        self.sent: list[SentLine] = []
        self.commands: list[bytes] = []
        self.path: str | None = None
        self.error: Exception | None = None
        self._master = self._slave = None
        self._wake_r = self._wake_w = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._hub = hub
        if hub is not None:
            hub.on_advance(self.advance_to)

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._wake_r, self._wake_w = os.pipe()
        self.path = os.ttyname(slave)
        if self.start_utc is None:
            self.start_utc = datetime.now(timezone.utc)
        self._start_posix = self.start_utc.timestamp()
        self._start_gps = float(gps_seconds_at(self._start_posix))
        self._out = bytearray()
        self._cmd = bytearray()
        self._silent = False                 # the link is lost: nothing leaves any more
        self._next_gps = self._first_epoch(self.world.clock.now())
        self._declare()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="gps-sim", daemon=True)
        self._thread.start()
        return self.path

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
        if self._hub is not None:
            self._hub.set_event("gps", None)
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # ---------------------------------------------------------------- time
    def receiver_gps(self, t_s: float) -> float:
        """Receiver time (GPS seconds, no leap seconds) at world time t_s: its epochs fall on
        whole periods of it; its UTC labels follow from it (23:59:60 in an inserted second)."""
        return self._start_gps + t_s + self.clock_offset_s

    def world_time_gps(self, gps_s: float) -> float:
        return gps_s - self._start_gps - self.clock_offset_s

    def receiver_utc(self, t_s: float) -> float:
        """Receiver UTC (POSIX s) at world time t_s."""
        day, sod = utc_parts(self.receiver_gps(t_s))
        return float(day + sod)

    def world_time(self, utc_posix_s: float) -> float:
        return self.world_time_gps(float(gps_seconds_at(utc_posix_s)))

    def _first_epoch(self, now: float) -> float:
        p = self.state.period_s
        return math.floor(self.receiver_gps(now) / p + 1e-9) * p + p

    # ---------------------------------------------------------------- serving loop
    def _serve(self):
        try:
            while not self._stop.is_set():
                wr = [self._master] if self._out else []
                # In virtual time the hub produces the epochs: this loop only answers commands
                # and flushes output, so it sleeps until there is one or the other.
                wait_s = self.loop_period_s if self._hub is None else 0.2
                r, _, _ = select.select([self._master, self._wake_r], wr, [], wait_s)
                if self._stop.is_set():
                    return
                data = self._read() if self._master in r else b""
                with self._lock:
                    if self._master is None:
                        return
                    if self._hub is not None:
                        self._serve_virtual(data)
                        continue
                    now = self.world.clock.now()
                    if self._lost(now):
                        self._out.clear()
                        continue
                    self._cmd += data
                    self._commands(now)
                    self._epochs(now)
                    self._flush()
        except Exception as e:  # kept for tests; the pty stays open so the driver sees silence
            self.error = e

    def _serve_virtual(self, data: bytes) -> None:
        """A command was sent at the hub's chosen time: an epoch due by then goes out first (in
        either order of this thread and advance_to, the host reads the same bytes), then the
        answer. A dead line ignores commands."""
        now = self._hub.t
        if data and not self._silent and not self._lost(now):
            self._epochs(now)
            self._cmd += data
            self._commands(now)
            self._declare()
        self._flush()
        self._count(rx=len(data))

    def _lost(self, t_s: float) -> bool:
        return self.faults.link_loss_at_s is not None and t_s >= self.faults.link_loss_at_s

    def advance_to(self, t_s: float) -> None:
        """Everything the receiver sends up to t_s (virtual time: called by the hub once every
        process has heard of t_s). A link lost before t_s goes silent at its own instant: the
        epochs before it arrive."""
        with self._lock:
            if self._master is None or self._silent:
                return
            loss = self.faults.link_loss_at_s
            if loss is not None and loss <= t_s:
                self._epochs(loss, before=True)
                self._flush()
                self._silent = True
                self._hub.set_event("gps", None)
                self._count()
                return
            self._epochs(t_s)
            self._flush()
            self._declare()
            self._count()

    def _declare(self) -> None:
        """Tell the hub when this receiver next speaks unasked: its next epoch's output."""
        if self._hub is None:
            return
        enabled = self.state.messages[self.port_letter]
        t = self.world_time_gps(self._next_gps) + self.latency_s if enabled else None
        self._hub.set_event("gps", t)

    def _count(self, rx: int = 0) -> None:
        if self._hub is not None:
            self._hub.note_sim_io("gps", rx=rx, pending=len(self._out))

    def _read(self) -> bytes:
        try:
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:       # no process has the pty open
                return b""
            raise

    def _flush(self):
        if not self._out:
            return
        try:
            n = os.write(self._master, self._out)
            del self._out[:n]
            if self._hub is not None and n:
                self._hub.note_sim_io("gps", tx=n, pending=len(self._out))
        except BlockingIOError:
            pass
        if len(self._out) > _MAX_PENDING_BYTES:
            del self._out[:len(self._out) - _MAX_PENDING_BYTES]

    def _emit(self, raw: bytes, now: float, t_epoch: float = math.nan, faults: bool = True):
        corrupted = False
        f = self.faults
        if faults and f.garbage_rate > 0 and self._rng.random() < f.garbage_rate:
            noise = self._rng.integers(0, 256, int(self._rng.integers(1, 8)), dtype=np.uint8)
            self._out += bytes(b for b in noise.tobytes() if b != ord("$"))
        if faults and f.corrupt_line_rate > 0 and self._rng.random() < f.corrupt_line_rate:
            b = bytearray(raw)
            i = int(self._rng.integers(1, len(b) - 2))      # never '$' nor the CR LF
            b[i] = b[i] ^ 0x01 if chr(b[i] ^ 0x01) not in "$*\r\n" else b[i] ^ 0x02
            raw, corrupted = bytes(b), True
        self._out += raw
        self.sent.append(SentLine(now, t_epoch, raw, corrupted))

    # ---------------------------------------------------------------- commands
    def _commands(self, now: float):
        while True:
            cut = min((i for i in (self._cmd.find(b"\r"), self._cmd.find(b"\n")) if i >= 0),
                      default=-1)
            if cut < 0:
                if len(self._cmd) > _MAX_COMMAND_BYTES:
                    self._cmd.clear()
                    self._emit(C.NAK, now, faults=False)
                return
            line, self._cmd = bytes(self._cmd[:cut]), self._cmd[cut + 1:]
            if line.strip():
                self.commands.append(line)
                self._emit(self._answer(line, now), now, faults=False)

    def _answer(self, line: bytes, now: float) -> bytes:
        try:
            f = C.split_command(line)
        except (ValueError, UnicodeDecodeError):
            return C.NAK
        st = self.state
        if f[:2] == ["PASHS", "NME"] and len(f) >= 3:
            if f[2] == "PER" and len(f) == 4:
                try:
                    per = float(f[3])
                except ValueError:
                    return C.NAK
                steps = per / 0.5
                if not (0.5 <= per <= 999.5) or abs(steps - round(steps)) > 1e-9:
                    return C.NAK
                st.period_s = per
                self._next_gps = self._first_epoch(now)
                return C.ACK
            if len(f) == 5 and f[3] in PORT_LETTERS and f[4] in ("ON", "OFF"):
                if f[2] == "ALL":
                    st.messages[f[3]] = set(OUTPUT_ORDER) if f[4] == "ON" else set()
                    return C.ACK
                if f[2] in OUTPUT_ORDER:
                    (st.messages[f[3]].add if f[4] == "ON" else st.messages[f[3]].discard)(f[2])
                    return C.ACK
            return C.NAK
        if f == ["PASHQ", "POS"]:
            gps = math.floor(self.receiver_gps(now) / st.period_s) * st.period_s
            return self._pos(self.source.fix_at(self.world_time_gps(gps)), gps)
        if f == ["PASHQ", "RID"] and self.rid_reply:
            # labkit's layout for the reply: receiver type, channel option, firmware, options,
            # boot version (unconfirmed on a real unit); a last field says what answers
            # (labkit.core.simulated), which a reader keeping the fields as sent tolerates.
            return C.sentence(f"PASHR,RID,UZ,12,{self.firmware},----,BC03,{SIMULATOR_MARK}")
        return C.NAK

    # ---------------------------------------------------------------- epochs
    def _epochs(self, now: float, before: bool = False):
        """Every epoch whose output is due by `now` (strictly before it with `before`)."""
        enabled = self.state.messages[self.port_letter]
        while (due := self.world_time_gps(self._next_gps) + self.latency_s) < now or (
                not before and due == now):
            gps = self._next_gps
            self._next_gps = gps + self.state.period_s
            if not enabled:
                continue
            t_epoch = self.world_time_gps(gps)
            fix = self.source.fix_at(t_epoch)
            for kind in OUTPUT_ORDER:
                if kind in enabled:
                    self._emit(self._message(kind, fix, gps), now, t_epoch)

    def _pos(self, fix: GpsFixTruth, gps: float) -> bytes:
        return C.build_pos(float(utc_parts(gps)[1]), has_fix=fix.has_fix, lat_deg=fix.lat_deg,
                           lon_deg=fix.lon_deg, h_m=fix.h_m, vel_ned_mps=fix.vel_ned_mps,
                           pdop=fix.pdop, hdop=fix.hdop, vdop=fix.vdop, n_sats=fix.n_sats,
                           solution_type=fix.solution_type, firmware=self.firmware,
                           vertical_unit=self.vertical_velocity_unit)

    def _message(self, kind: str, fix: GpsFixTruth, gps: float) -> bytes:
        day_start, sod = (float(v) for v in utc_parts(gps))
        day = datetime.fromtimestamp(day_start, timezone.utc).date()
        pos = dict(has_fix=fix.has_fix, lat_deg=fix.lat_deg, lon_deg=fix.lon_deg)
        tk = self.talker
        if kind == "POS":
            return self._pos(fix, gps)
        if kind == "GGA":
            return C.build_gga(sod, h_m=fix.h_m, n_sats=fix.n_sats, hdop=fix.hdop,
                               solution_type=fix.solution_type, geoid_sep_m=self.geoid_sep_m,
                               talker=tk, **pos)
        if kind == "GSA":
            return C.build_gsa(has_fix=fix.has_fix, pdop=fix.pdop, hdop=fix.hdop, vdop=fix.vdop,
                               prns=range(1, fix.n_sats + 1), talker=tk)
        if kind == "RMC":
            return C.build_rmc(sod, day, vel_ned_mps=fix.vel_ned_mps, talker=tk, **pos)
        if kind == "VTG":
            return C.build_vtg(has_fix=fix.has_fix, vel_ned_mps=fix.vel_ned_mps, talker=tk)
        return C.build_zda(sod, day, talker=tk)
