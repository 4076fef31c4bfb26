"""Simulated ACL3000 controller: the ACL command set over TCP on 127.0.0.1, one gimbal per axis.

`AclController` executes parsed lines against `ProfiledGimbal`s installed into the world, so the
IMU simulator sees exactly the motion the table driver commanded. `TableSimulator` serves it in
either framing: 'tcp' (error code + length + text for every line) or 'gpib' (LF-terminated replies
to queries only, errors left in the queue for `:Query:Error?`). Neither the TCP header's byte
order nor the reply terminator is confirmed by a public source, so each variant is an option.
"""
from __future__ import annotations

import os
import re
import socket
import struct
import threading
from dataclasses import dataclass

from labkit.core.axes import AxisLimits, full_envelope
from labkit.core.simulated import SIMULATOR_MARK
from labkit.sim.acl_parser import ERRORS, AclParseError, Unit, parse_line
from labkit.core.angles import wrap_deg
from labkit.sim.kinematics import AbsoluteLimits, GimbalError, ModeLimit, ProfiledGimbal
from labkit.sim.timed import TimedActions
from labkit.sim.world import World

# The model field says what answers (labkit.core.simulated): a session is marked simulated by it.
DEFAULT_IDN = f"ACUTRONIC,ACL3000 ({SIMULATOR_MARK}),SIM-53M2B,1.0"
# Each simulator serving on a socket answers with a serial of its own (the third field), as two
# controllers would: one controller reached two ways is one identity, two simulators are two.
SIM_IDN = f"ACUTRONIC,ACL3000 ({SIMULATOR_MARK}),SIM-53M2B-{{pid}}-{{port}},1.0"
_MODE_WORD = {"off": "Off", "position": "Position", "rate": "Rate", "synthesis": "Synthesis",
              "abort": "Abort"}
_INTERLOCK_WORD = {"close": "Close", "open": "Open", "fault": "Fault"}
_NO_LIMIT = 1.0e38          # what :Limit:Absolute? reports for a continuous axis
_VTRIP_FACTOR = 1.1         # factory velocity trip, above the factory rate limit
_JERK_DPS3 = 10000.0
_ESR_EXEC, _ESR_CMD = 1 << 4, 1 << 5
_QUICKACK = getattr(socket, "TCP_QUICKACK", None)
# Reply endings: tcp (inside the counted text, or after it) and gpib (after the text).
TCP_TERMINATORS = {"none": (b"", b""), "nul_counted": (b"\x00", b""), "nul_uncounted": (b"", b"\x00"),
                   "cr": (b"\r", b""), "lf": (b"\n", b""), "crlf": (b"\r\n", b"")}
GPIB_TERMINATORS = {"lf": b"\n", "crlf": b"\r\n", "nul_lf": b"\x00\n", "lf_nul": b"\n\x00"}


class ExecError(Exception):
    def __init__(self, code: int, text: str):
        super().__init__(text)
        self.code, self.text = code, text


@dataclass
class TableFaults:
    """Faults to inject, at simulated-clock instants (seconds on world.clock)."""

    interlock_fault_at_s: float | None = None
    velocity_trip_at_s: float | None = None
    axis: str = "outer"
    # A controller that refuses to stop: 'mode' answers :Mode:Off of a moving axis with an
    # execution error, 'interlock' refuses :Interlock:Open, 'both' refuses both (on `axis`).
    refuse_stop: str | None = None
    refuse_stop_until_s: float | None = None     # the refusal ends then (None: never)
    # A controller that refuses one command mid-procedure: every command line (not a query)
    # starting with this text (case and spacing ignored) gets an execution error.
    reject_command: str | None = None
    # A controller that acknowledges and ignores: every command line matching this regular
    # expression (whole line, case ignored) is answered OK and not executed.
    ignore_command: str | None = None
    # Another client of the controller: this line is executed at that instant, as if sent on a
    # second connection (the command log marks it `other-client`).
    foreign_command: str | None = None
    foreign_command_at_s: float | None = None
    # The controller restarts: every connection is reset, new ones are refused for restart_s,
    # every axis stops (off, interlock open) and the limits go back to the factory's.
    restart_at_s: float | None = None
    restart_s: float = 2.0
    # The link goes down for link_down_s: 'reset' (connections reset, new ones refused) or
    # 'deaf' (connections stay, nothing is answered; lines sent meanwhile are lost).
    link_down_at_s: float | None = None
    link_down_s: float = 10.0
    link_down: str = "reset"
    # How many clients the controller serves at once (None: any number), and what it does with
    # one more: 'refuse' (reset at once) or 'replace' (the oldest is reset, the new one served).
    max_clients: int | None = None
    extra_client: str = "refuse"
    # A controller that takes and reads back High/Low position limits but does not enforce
    # them (nothing in the references says how the ACL3000 clamps): 'enforced' | 'unenforced'.
    position_limits: str = "enforced"

    def __post_init__(self):
        if self.link_down not in ("reset", "deaf"):
            raise ValueError(f"link_down must be reset or deaf, got {self.link_down!r}")
        if self.extra_client not in ("refuse", "replace"):
            raise ValueError(f"extra_client must be refuse or replace, got {self.extra_client!r}")
        if self.position_limits not in ("enforced", "unenforced"):
            raise ValueError(f"position_limits must be enforced or unenforced, got "
                             f"{self.position_limits!r}")
        if (self.foreign_command is None) != (self.foreign_command_at_s is None):
            raise ValueError("foreign_command and foreign_command_at_s go together")
        if self.max_clients is not None and self.max_clients < 1:
            raise ValueError(f"max_clients must be at least 1, got {self.max_clients!r}")


@dataclass(frozen=True)
class WatchdogEmulation:
    """An opt-in host-link watchdog (none is documented for the real controller). The last arm
    line arms it; unless the kick line comes within period_s of the previous arm or kick, every
    axis goes to OFF and its interlock opens. A disarm line stops it."""

    arm: tuple[str, ...]
    kick: str
    period_s: float
    disarm: tuple[str, ...] = ()

    @classmethod
    def of(cls, cfg) -> "WatchdogEmulation":
        """From a station's `table.watchdog` (labkit.core.station.WatchdogConfig)."""
        return cls(tuple(cfg.arm), cfg.kick, float(cfg.period_s), tuple(cfg.disarm))

    def __post_init__(self):
        if not self.arm or not self.period_s > 0:
            raise ValueError("a watchdog needs at least one arm line and a period > 0")


def _normal(line: str) -> str:
    return " ".join(line.split()).upper()


def _f(x: float) -> str:
    return f"{x:.6f}"


class AclController:
    """The controller's state and command semantics; thread-safe, one frame per line."""

    def __init__(self, world: World, axes: dict[str, AxisLimits] | None = None, idn: str = DEFAULT_IDN,
                 faults: TableFaults | None = None, *, ignored_commands: tuple[str, ...] = (),
                 watchdog: WatchdogEmulation | None = None):
        self.world, self.clock, self.idn = world, world.clock, idn
        self.axes = dict(full_envelope() if axes is None else axes)
        self.by_number = {c.number: name for name, c in self.axes.items()}
        self.gimbals: dict[str, ProfiledGimbal] = {}
        for name, c in self.axes.items():
            g = ProfiledGimbal(self.clock, AbsoluteLimits(
                c.max_rate_dps, c.max_accel_dps2, _JERK_DPS3, c.position_min_deg, c.position_max_deg,
                c.max_rate_dps * _VTRIP_FACTOR), name=name)
            self.gimbals[name] = world.gimbals[name] = g
        self.lockout, self.format = False, "Float"
        self.errors: list[tuple[int, str]] = []
        self.esr = self.ese = self.sre = 0
        self._lock = threading.Lock()
        f = self.faults = faults or TableFaults()
        if f.axis not in self.gimbals and (f.interlock_fault_at_s is not None
                                           or f.velocity_trip_at_s is not None):
            raise ValueError(f"fault axis {f.axis!r} is not one of {', '.join(self.gimbals)}")
        if f.interlock_fault_at_s is not None:
            self.gimbals[f.axis].schedule_fault(f.interlock_fault_at_s, "interlock fault")
        if f.velocity_trip_at_s is not None:
            self.gimbals[f.axis].schedule_fault(f.velocity_trip_at_s, "velocity trip")
        # Test option: command lines acknowledged OK and not executed (a controller that
        # silently ignores them), as regular expressions matched against the whole line.
        self.unenforced: dict[tuple[str, str], float] = {}
        ignored = tuple(ignored_commands) + ((f.ignore_command,) if f.ignore_command else ())
        self.ignored = [re.compile(p, re.IGNORECASE) for p in ignored]
        if f.restart_at_s is not None:
            for g in self.gimbals.values():
                g.schedule_stop(f.restart_at_s, "controller restart", cancellable=False)
        self.watchdog = watchdog
        self.watchdog_deadline_s: float | None = None    # armed until then, unless kicked
        self.watchdog_expired_at_s: float | None = None

    # --- one line -----------------------------------------------------------------------------
    def execute(self, line: str) -> tuple[float, int, str]:
        """(t_s, code, reply text); text is 'OK' for a line with no query."""
        with self._lock:
            t = self.clock.now()
            for g in self.gimbals.values():
                g.update(t)
            if self.watchdog is not None:
                wd = self._watchdog_line(line, t)
                if wd is not None:
                    return (t, 0, "OK") if wd == "OK" else (t, self._error(wd[0], wd[1], _ESR_EXEC), wd[1])
            if "?" not in line and any(p.fullmatch(line.strip()) for p in self.ignored):
                return t, 0, "OK"
            reject = self.faults.reject_command
            if reject and "?" not in line and _normal(line).startswith(_normal(reject)):
                text = f"command refused (injected fault): {line.strip()}"
                return t, self._error(-200, text, _ESR_EXEC), text
            try:
                units = parse_line(line)
            except AclParseError as e:
                return t, self._error(e.code, e.text, _ESR_CMD), e.text
            replies = []
            for unit in units:
                try:
                    out = self._run(unit, t)
                except ExecError as e:
                    return t, self._error(e.code, e.text, _ESR_EXEC), e.text
                except GimbalError as e:
                    return t, self._error(e.code, str(e), _ESR_EXEC), str(e)
                if unit.query:
                    replies.append(out)
            return t, 0, ";".join(replies) if replies else "OK"

    def _watchdog_line(self, line: str, t: float):
        """None for a line that is not the watchdog's; else 'OK' or (code, text)."""
        wd, key = self.watchdog, _normal(line)
        if self.watchdog_deadline_s is not None and t >= self.watchdog_deadline_s:
            self.watchdog_expired_at_s, self.watchdog_deadline_s = self.watchdog_deadline_s, None
        if key in map(_normal, wd.disarm):
            self.watchdog_deadline_s = None
            for g in self.gimbals.values():
                g.cancel_stops()
            return "OK"
        arming = key == _normal(wd.arm[-1])
        if key == _normal(wd.kick) and not arming:
            if self.watchdog_deadline_s is None:
                if self.watchdog_expired_at_s is not None:
                    return -200, (f"host-link watchdog expired at t={self.watchdog_expired_at_s:.6f} s: "
                                  "every axis was stopped and its interlock opened; arm it again")
                return -221, "host-link watchdog is not armed"
        elif not arming:
            return "OK" if key in map(_normal, wd.arm) else None
        self.watchdog_deadline_s = t + wd.period_s
        self.watchdog_expired_at_s = None
        for g in self.gimbals.values():
            g.cancel_stops()
            g.schedule_stop(self.watchdog_deadline_s, "host-link watchdog expired")
        return "OK"

    def _error(self, code: int, text: str, esr_bit: int) -> int:
        self.esr |= esr_bit
        if len(self.errors) < 16:
            self.errors.append((code, text))
        else:
            self.errors[-1] = (-350, ERRORS[-350])
        return code

    # --- helpers ------------------------------------------------------------------------------
    def _targets(self, arg) -> list[ProfiledGimbal]:
        if arg == "ALL":
            return list(self.gimbals.values())
        if arg not in self.by_number:
            raise ExecError(-224, f"axis {arg} is not present (axes {', '.join(map(str, self.by_number))})")
        return [self.gimbals[self.by_number[arg]]]

    def _one(self, arg) -> ProfiledGimbal:
        return self._targets(arg)[0]

    def _dyn(self, g: ProfiledGimbal, t: float) -> int:
        pos_done, rate_done = g.profile_complete(t)
        return ((g.interlock == "close") | (g.interlock == "fault") << 1 | pos_done << 8 | rate_done << 9)

    def _limit_check(self, g: ProfiledGimbal, rate=None, acc=None):
        a = g.absolute
        for what, v, top in (("rate", rate, a.rate_dps), ("acceleration", acc, a.accel_dps2)):
            if v is not None and not 0 < v <= top:
                raise ExecError(-222, f"{g.name} axis: {what} limit {v} outside (0, {top}]")

    # --- command semantics --------------------------------------------------------------------
    def _run(self, u: Unit, t: float) -> str | None:
        key, a = u.key, u.args
        if key == "*IDN?":
            return self.idn
        if key == "*STB?":  # bit 0 system interlock closed, 1 axis fault, 2 error queue, 5 ESB
            states = [g.interlock for g in self.gimbals.values()]
            stb = ("close" in states) | ("fault" in states) << 1 | bool(self.errors) << 2 \
                | bool(self.esr & self.ese) << 5
            return str(int(stb))
        if key == "*ESR?":
            v, self.esr = self.esr, 0
            return str(v)
        if key in ("*ESE", "*SRE"):
            setattr(self, key[1:].lower(), a[0])
            return None
        if key in ("*ESE?", "*SRE?"):
            return str(getattr(self, key[1:-1].lower()))
        if key == "*CLS":
            self.errors.clear()
            self.esr = 0
            return None
        if key == "*OPC?":
            return "1"
        sub = u.path[0]
        handler = getattr(self, f"_{sub.lower()}")
        return handler(u, t)

    def _demand(self, u: Unit, t: float):
        leaf, a = u.path[1], u.args
        if u.query:
            g = self._one(a[0])
            if leaf == "Position":
                return _f(g.demand_position_deg)
            if leaf == "Rate":
                return _f(g.demand_rate_dps)
            return ",".join(_f(x) for x in g.oscillator)
        for g in self._targets(a[0]):
            if leaf == "Position":
                g.demand_position(a[1], t)
            elif leaf == "DeltaPosition":
                g.demand_position(a[1], t, delta=True)
            elif leaf == "Rate":
                if abs(a[1]) > g.absolute.rate_dps:
                    raise ExecError(-222, f"{g.name} axis: rate {a[1]} exceeds {g.absolute.rate_dps} deg/s")
                g.demand_rate(a[1], t)
            else:
                amp, f_hz, ph = a[1:]
                if amp < 0 or f_hz <= 0:
                    raise ExecError(-222, f"{g.name} axis: oscillator needs amplitude >= 0 and frequency > 0")
                g.demand_oscillator(amp, f_hz, ph, t)
        return None

    def _refused(self, g: ProfiledGimbal, what: str, t: float) -> bool:
        f = self.faults
        return (f.refuse_stop in (what, "both") and g.name == f.axis
                and not (what == "mode" and g.mode == "off")
                and not (f.refuse_stop_until_s is not None and t >= f.refuse_stop_until_s))

    def factory_reset(self, t: float) -> None:
        """What a restart leaves: factory limits, no soft limits, no lockout, empty queues (the
        axes were stopped at the restart's instant)."""
        with self._lock:
            for g in self.gimbals.values():
                g.update(t)
                a = g.absolute
                for letter in g.limits:
                    g.set_limit(letter, ModeLimit(a.rate_dps, a.accel_dps2, a.jerk_dps3), t)
                g.position_min_deg, g.position_max_deg = a.position_min_deg, a.position_max_deg
                g.vtrip_dps = a.vtrip_dps
            self.lockout, self.format = False, "Float"
            self.errors.clear()
            self.esr = self.ese = self.sre = 0

    def _mode(self, u: Unit, t: float):
        if u.query:
            return _MODE_WORD[self._one(u.args[0]).mode]
        mode = u.path[1].lower() if len(u.path) > 1 else u.args[1]   # :Mode:Rate 1 = :Mode 1,rate
        if mode == "arate":
            raise ExecError(-221, "absolute-rate mode is not simulated")
        for g in self._targets(u.args[0]):
            if mode == "off" and self._refused(g, "mode", t):
                raise ExecError(-200, f"{g.name} axis: mode change refused (injected fault)")
            g.set_mode(mode, t)
        return None

    def _interlock(self, u: Unit, t: float):
        if u.query:
            return _INTERLOCK_WORD[self._one(u.args[0]).interlock]
        leaf = u.path[1]
        if leaf == "Reset":
            for g in self.gimbals.values():
                g.reset_faults(t)
            return None
        for g in self._targets(u.args[0]):
            if leaf == "Open" and self._refused(g, "interlock", t):
                raise ExecError(-200, f"{g.name} axis: interlock open refused (injected fault)")
            g.close_interlock(t) if leaf == "Close" else g.open_interlock(t)
        return None

    def _read(self, u: Unit, t: float):
        leaf = u.path[1]
        if leaf == "Variable":
            axis, var = divmod(u.args[0], 1000)
            if var not in (82, 83, 84):
                raise ExecError(-224, f"variable {u.args[0]} is not simulated (axis*1000 + 82/83/84)")
            leaf = {82: "Position", 83: "Rate", 84: "Acceleration"}[var]
            g = self._one(axis)
        else:
            g = self._one(u.args[0])
        p, v, acc = g.state_at(t)
        if leaf == "Position":
            return _f(wrap_deg(p) if g.continuous else p)
        return _f(v if leaf == "Rate" else acc)

    def _limit(self, u: Unit, t: float):
        a = u.args
        leaf = u.path[1] if len(u.path) > 1 else None
        if leaf is None:
            if u.query:
                lim = self._one(a[0]).limits[a[1]]
                return ",".join(_f(x) for x in (lim.rate_dps, lim.accel_dps2, lim.jerk_dps3))
            for g in self._targets(a[0]):
                self._limit_check(g, a[2], a[3])
                jerk = a[4] if len(a) > 4 else g.limits[a[1]].jerk_dps3
                g.set_limit(a[1], ModeLimit(a[2], a[3], jerk), t)
            return None
        if leaf == "Absolute":
            g = self._one(a[0])
            x = g.absolute
            lo = _NO_LIMIT * -1 if x.position_min_deg is None else x.position_min_deg
            hi = _NO_LIMIT if x.position_max_deg is None else x.position_max_deg
            return ",".join(_f(v) if abs(v) < _NO_LIMIT else f"{v:.1E}"
                            for v in (x.rate_dps, x.accel_dps2, x.jerk_dps3, lo, hi, x.vtrip_dps))
        if leaf in ("Rate", "Acceleration"):
            letter = a[0]
            if u.query:
                lim = self._one(a[1]).limits[letter]
                return _f(lim.rate_dps if leaf == "Rate" else lim.accel_dps2)
            for g in self._targets(a[1]):
                old = g.limits[letter]
                rate, acc = (a[2], old.accel_dps2) if leaf == "Rate" else (old.rate_dps, a[2])
                self._limit_check(g, rate, acc)
                g.set_limit(letter, ModeLimit(rate, acc, old.jerk_dps3), t)
            return None
        if u.query:  # HighPosition, LowPosition, Vtrip
            g = self._one(a[0])
            v = {"HighPosition": g.position_max_deg, "LowPosition": g.position_min_deg,
                 "Vtrip": g.vtrip_dps}[leaf]
            v = self.unenforced.get((g.name, leaf), v)
            return f"{_NO_LIMIT:.1E}" if v is None else _f(v)
        for g in self._targets(a[0]):
            x, v = g.absolute, a[1]
            if leaf == "Vtrip":
                if not 0 < v <= x.vtrip_dps:
                    raise ExecError(-222, f"{g.name} axis: velocity trip {v} outside (0, {x.vtrip_dps}]")
                g.set_soft_limits(vtrip_dps=v, t_s=t)
                continue
            # A continuous axis takes soft position limits too (a lab may fence an axis whose
            # cables would wind up); a limited one only inside its factory range.
            continuous = x.position_min_deg is None and x.position_max_deg is None
            if not continuous and not x.position_min_deg <= v <= x.position_max_deg:
                raise ExecError(-222, f"{g.name} axis: {v} deg outside the factory range "
                                      f"[{x.position_min_deg}, {x.position_max_deg}]")
            if self.faults.position_limits == "unenforced":
                self.unenforced[(g.name, leaf)] = float(v)      # read back, never applied
                continue
            g.set_soft_limits(t_s=t, **({"high_deg": v} if leaf == "HighPosition" else {"low_deg": v}))
        return None

    def _query(self, u: Unit, t: float):
        if u.path[1] == "System":
            nums = sorted(self.by_number)
            return ",".join(map(str, [len(nums)] + nums))
        if u.args:
            code = u.args[0]
            if code not in ERRORS:
                raise ExecError(-224, f"unknown error code {code}")
            return f'"{ERRORS[code]}"'
        code, text = self.errors.pop(0) if self.errors else (0, ERRORS[0])
        return f'{code},"{text}"'

    def _status(self, u: Unit, t: float):
        reg, bit = u.args[0], (u.args[1] if len(u.args) > 1 else None)
        if not (reg.startswith("A") and reg.endswith("DYN") and reg[1:-3].isdigit()):
            raise ExecError(-224, f"register {reg} is not simulated (A<n>DYN)")
        value = self._dyn(self._one(int(reg[1:-3])), t)
        if bit is None:
            return str(value)
        if not 0 <= bit < 32:
            raise ExecError(-222, f"bit {bit} outside 0..31")
        return str(value >> bit & 1)

    def _utility(self, u: Unit, t: float):
        leaf = u.path[1]
        if leaf == "Lockout":
            if u.query:
                return "ON" if self.lockout else "OFF"
            self.lockout = u.args[0]
            return None
        if u.query:
            return self.format
        if u.args[0] != "Float":
            raise ExecError(-221, "the simulator answers in Float format only")
        self.format = "Float"
        return None


class TableSimulator:
    """ACL3000 simulator on 127.0.0.1; installs one ProfiledGimbal per axis into the world.

    Link faults (TableFaults: a restart, a link down, a controller serving few clients) act on
    the sockets at their instants of the world's clock (`hub`: the lockstep hub in virtual
    time, so they come at exact instants whatever the machine's load)."""

    def __init__(self, world: World, *, framing: str = "tcp", host: str = "127.0.0.1", port: int = 0,
                 axes: dict[str, AxisLimits] | None = None, idn: str | None = None,
                 faults: TableFaults | None = None, log_path: str | None = None,
                 byteorder: str = "little", terminator: str | None = None,
                 ignored_commands: tuple[str, ...] = (), watchdog: WatchdogEmulation | None = None,
                 hub=None):
        """terminator: tcp none (default) | nul_counted | nul_uncounted | cr | lf | crlf;
        gpib lf (default) | crlf | nul_lf | lf_nul. byteorder: of the tcp header words.
        idn: None answers SIM_IDN, with a serial of this simulator's own."""
        if framing not in ("tcp", "gpib"):
            raise ValueError(f"framing must be 'tcp' or 'gpib', got {framing!r}")
        ends = TCP_TERMINATORS if framing == "tcp" else GPIB_TERMINATORS
        terminator = ("none" if framing == "tcp" else "lf") if terminator is None else terminator
        if terminator not in ends:
            raise ValueError(f"{framing} terminator must be one of {', '.join(ends)}, got {terminator!r}")
        if byteorder not in ("little", "big"):
            raise ValueError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
        self.terminator, self._end = terminator, ends[terminator]
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulator binds the loopback interface only, not {host!r}")
        self.world, self.framing, self.host, self.port = world, framing, "127.0.0.1", port
        self.faults = faults = faults if faults is not None else TableFaults()
        self._idn = idn
        self.controller = AclController(world, axes, idn or DEFAULT_IDN, faults,
                                        ignored_commands=ignored_commands, watchdog=watchdog)
        self.log_path, self.resource = log_path, ""
        self.log_error: str | None = None
        self.command_log: list[tuple[float, str]] = []
        self._head = struct.Struct("<iI" if byteorder == "little" else ">iI")
        self._log_lock = threading.Lock()
        self._log_file = None
        self._server: socket.socket | None = None
        self._clients: list[socket.socket] = []
        self._clients_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self._down = 0                     # link faults in force: connections refused or ignored
        self._deaf = 0
        self._actions = TimedActions(world.clock, hub, "table")

    def gimbal(self, axis: str) -> ProfiledGimbal:
        return self.controller.gimbals[axis]

    def start(self) -> str:
        self._listen()
        if self.log_path:
            self._log_file = open(self.log_path, "a", encoding="utf-8")
        self._stopping.clear()
        th = threading.Thread(target=self._accept, name="acl3000-sim-accept", daemon=True)
        th.start()
        self._threads.append(th)
        self.resource = f"TCPIP0::127.0.0.1::{self.port}::SOCKET"
        if self._idn is None:
            self.controller.idn = SIM_IDN.format(pid=os.getpid(), port=self.port)
        self._schedule_faults()
        return self.resource

    def _listen(self) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.host, self.port))
        srv.listen(4)
        srv.settimeout(0.2)
        self._server, self.port = srv, srv.getsockname()[1]

    def _unlisten(self) -> None:
        srv, self._server = self._server, None
        if srv is not None:
            try:
                srv.shutdown(socket.SHUT_RDWR)   # wakes the accept at once (Linux)
            except OSError:
                pass
            srv.close()

    # --- link faults, at their instants -------------------------------------------------------
    def _schedule_faults(self) -> None:
        f, act = self.faults, self._actions
        if f.restart_at_s is not None:
            act.at(f.restart_at_s, self._restart)
            act.at(f.restart_at_s + f.restart_s, lambda t: self._link_up("restart over"))
        if f.link_down_at_s is not None:
            act.at(f.link_down_at_s, self._link_down)
            act.at(f.link_down_at_s + f.link_down_s, lambda t: self._link_up("link back"))
        if f.foreign_command_at_s is not None:
            act.at(f.foreign_command_at_s, self._foreign)
        act.start()

    def _restart(self, t: float) -> None:
        self._log(t, "restart (every connection reset, the axes stopped)", "event")
        self._down += 1
        self._reset_everyone()
        self.controller.factory_reset(t)

    def _link_down(self, t: float) -> None:
        self._log(t, f"link down ({self.faults.link_down})", "event")
        if self.faults.link_down == "deaf":
            self._deaf += 1
            return
        self._down += 1
        self._reset_everyone()

    def _link_up(self, what: str) -> None:
        t = self.world.clock.now()
        self._log(t, what, "event")
        if self._deaf and what == "link back" and self.faults.link_down == "deaf":
            self._deaf -= 1
            return
        self._down = max(0, self._down - 1)
        if not self._down and self._server is None and not self._stopping.is_set():
            self._listen()

    def _foreign(self, t: float) -> None:
        line = self.faults.foreign_command
        _, code, text = self.controller.execute(line)
        self._log(t, line, "other-client" + ("" if code == 0 else f" refused {code}: {text}"))

    def _reset_everyone(self) -> None:
        """Every connection reset (RST), and none taken while the fault lasts."""
        self._unlisten()
        with self._clients_lock:
            clients, self._clients = list(self._clients), []
        for c in clients:
            _reset(c)

    # --- serving ------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stopping.set()
        self._actions.stop()
        self._unlisten()
        with self._clients_lock:
            clients, self._clients = list(self._clients), []
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads.clear()
        self._close_log()

    def _close_log(self) -> None:
        f, self._log_file = self._log_file, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def _accept(self):
        while not self._stopping.is_set():
            srv = self._server
            if srv is None:                       # refusing connections for now
                self._stopping.wait(0.02)
                continue
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            except OSError:
                continue                          # closed for a link fault, or stopping
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if not self._admit(conn):
                continue
            th = threading.Thread(target=self._serve, args=(conn,), name="acl3000-sim-client", daemon=True)
            th.start()
            self._threads.append(th)

    def _admit(self, conn: socket.socket) -> bool:
        """A controller serving few clients: the new one reset, or the oldest."""
        f = self.faults
        with self._clients_lock:
            if f.max_clients is not None and len(self._clients) >= f.max_clients:
                if f.extra_client == "refuse":
                    _reset(conn)
                    return False
                oldest = self._clients.pop(0)
                _reset(oldest)
            self._clients.append(conn)
        return True

    def _serve(self, conn: socket.socket):
        buf = b""
        try:
            while not self._stopping.is_set():
                try:
                    data = conn.recv(65536)
                except OSError:
                    return
                if not data:
                    return
                if _QUICKACK is not None:  # gpib framing sends no reply to a command: ACK at once, or
                    try:                   # the client's next line waits out Nagle + delayed ACK
                        conn.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
                    except OSError:
                        pass
                buf += data
                *lines, buf = buf.split(b"\n")
                if self._deaf:             # a link that carries nothing: the lines are lost
                    continue
                out = b"".join(self._reply(raw.rstrip(b"\r").decode("ascii", "replace")) for raw in lines)
                if out:
                    try:
                        conn.sendall(out)
                    except OSError:
                        return
        finally:
            with self._clients_lock:
                if conn in self._clients:
                    self._clients.remove(conn)
            try:
                conn.close()
            except OSError:
                pass

    def _log(self, t: float, line: str, note: str = "") -> None:
        with self._log_lock:
            self.command_log.append((t, line if not note else f"{line}\t{note}"))
            if self._log_file is not None:
                try:
                    self._log_file.write(f"{t:.6f}\t{line}" + (f"\t{note}" if note else "") + "\n")
                    self._log_file.flush()
                except OSError as e:       # a full disk: the controller goes on, unlogged
                    self.log_error = f"{self.log_path}: {e}"
                    self._close_log()

    def _reply(self, line: str) -> bytes:
        if not line.strip():
            return b""
        t, code, text = self.controller.execute(line)
        self._log(t, line)
        if self.framing == "tcp":
            counted, after = self._end
            body = text.encode("ascii", "replace") + counted
            return self._head.pack(code, len(body)) + body + after
        if code != 0 or text == "OK":   # gpib: only a good line with queries gets an answer
            return b""
        return text.encode("ascii", "replace") + self._end


def _reset(conn: socket.socket) -> None:
    """Close with a reset (RST), as a controller that drops the connection does. A thread of
    ours blocked reading it is woken (SHUT_RD sends nothing); the reset goes out once the last
    reference is gone."""
    for op in (lambda: conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0)),
               lambda: conn.shutdown(socket.SHUT_RD), conn.close):
        try:
            op()
        except OSError:
            pass
