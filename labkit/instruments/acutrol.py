"""Driver for the Acutronic ACL3000 (Acutrol3000) controller of the Contraves 53M-2B table.

Two framings over a VISA resource:
  'gpib'  plain LF-terminated replies, to queries only (GPIB0::1::INSTR in the lab);
  'tcp'   every line answered by two 32-bit words (error code, text length) then the text
          (TCPIP0::host::port::SOCKET; the simulator listens on 127.0.0.1).
No public source confirms the TCP header's byte order or how a reply's text ends, so the reader
takes either byte order and a text ending in NUL (counted or not), CR, LF, CRLF or nothing.
One way in: the driver sends the command lines it is given (`send`), and a run's are the lines
of its plan, formed by labkit.instruments.acl_commands and checked against the station's
envelope by the plan compiler (labkit.procedure.plan) before anything is sent. Otherwise it asks
(identity, axes, read-back, the limits held, the waits) and stops (`safe_stop`). Axis numbers
and limits are station configuration (`AxisLimits`), never code.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol, Sequence

from labkit.core.angles import wrap_deg
from labkit.core.axes import AxisName, AxisLimits, full_envelope
from labkit.core.clock import RealClock
from labkit.core.errors import AclError, EnvelopeError, LinkLost, TableError, TableFault
from labkit.core.station import LimitForm, WatchdogConfig
from labkit.instruments.acl_commands import (
    LimitReadback, commands_safe_stop, interlock_of_reply, limit_readback_queries, mode_of_reply,
    parse_limit_readback, query_axis_state)
from labkit.instruments.protocols import AxisState, Cancelled, SafeStopReport, TableState

POSITION_COMPLETE_BIT, RATE_COMPLETE_BIT = 8, 9   # per-axis dynamic register A<n>DYN
# A reply is at most 65535 bytes (a three-axis poll is ~200): then a non-zero length read in the
# wrong byte order is >= 65536, so at most one reading of the header is ever plausible.
_MAX_REPLY = 0xFFFF
_MAX_CODE = 0x7FFF          # SCPI and device error codes are small signed numbers
_COUNTED_ENDS = (b"\r\n", b"\x00", b"\r", b"\n")
_GPIB_ENDS = (b"\x00\r\n", b"\x00\n", b"\r\n", b"\n", b"\x00")
_log = logging.getLogger(__name__)
SENT_KEEP = 1000          # lines of `Acutrol.sent` kept (a day-long run sends about a million)


class _NoReply(TableError):
    """The reply did not come within the timeout."""


@dataclass
class TcpFramingSeen:
    """What the reader has learned of the controller's TCP framing."""

    byteorder: str | None = None      # of the header words, once a reply told them apart
    trailer: bytes | None = None      # uncounted bytes after each text; None until the first reply


class _VisaLink(Protocol):
    """The calls this driver makes on a pyvisa message-based resource."""

    timeout: Any                  # ms; pyvisa's property takes numbers and None

    def write_raw(self, message: bytes) -> int: ...
    def read_raw(self, size: int | None = None) -> bytes: ...
    def read_bytes(self, count: int) -> bytes: ...
    def close(self) -> None: ...


class Acl3000:
    """ACL3000 over GPIB-style or TCP framing; axes are addressed by station name."""

    def __init__(self, resource: str, *, framing: str = "tcp",
                 axes: Mapping[AxisName, AxisLimits] | None = None,
                 timeout_s: float = 2.0, clock=None, visa_library: str = "@py",
                 tcp_length_byteorder: str = "little", position_tol_deg: float = 0.001,
                 rate_tol_dps: float = 0.01, use_status_bits: bool = True, poll_s: float = 0.05,
                 safe_timeout_s: float = 0.5, resource_manager=None,
                 limit_form: LimitForm | None = None, watchdog: WatchdogConfig | None = None):
        if framing not in ("tcp", "gpib"):
            raise TableError(f"{resource}: framing must be 'tcp' or 'gpib', got {framing!r}")
        if tcp_length_byteorder not in ("little", "big"):
            raise TableError(f"{resource}: tcp_length_byteorder must be 'little' or 'big', "
                             f"got {tcp_length_byteorder!r}")
        envelope = full_envelope() if axes is None else axes
        numbers = [c.number for c in envelope.values()]
        if len(set(numbers)) != len(numbers):
            raise TableError(f"{resource}: two axes share an ACL axis number: {numbers}")
        self.resource, self.framing = resource, framing
        # names as the caller gives them: every method checks the name it is handed (_number)
        self.axes: dict[str, AxisLimits] = {name: c for name, c in envelope.items()}
        self.timeout_s, self.safe_timeout_s, self.poll_s = timeout_s, safe_timeout_s, poll_s
        self.clock = clock if clock is not None else RealClock()
        self.visa_library = visa_library
        self.position_tol_deg, self.rate_tol_dps = position_tol_deg, rate_tol_dps
        self.use_status_bits = use_status_bits
        self.sent: list[str] = []       # the latest lines sent, oldest first (SENT_KEEP at most)
        # Only a preference now: the reader takes whichever byte order gives a plausible header.
        self.tcp_length_byteorder = tcp_length_byteorder
        self._rm, self._stale = resource_manager, False
        self._inst: _VisaLink | None = None
        self._lock = threading.RLock()
        self.limit_form = limit_form if limit_form is not None else LimitForm()
        self.framing_seen = TcpFramingSeen()
        self.watchdog, self.watchdog_armed = watchdog, False
        self.watchdog_error: str | None = None
        self._kicked_at = -math.inf
        # A link that failed is reconnected at the next line, and said so: on_link_event(text,
        # level) hears of every loss and reconnection with its duration; after a reconnection
        # `verify` (if set) checks the controller still holds what it was told, before that
        # next line goes (it raises TableError when not: a restarted controller).
        self.on_link_event: Callable[[str, str], None] | None = None
        self.verify: Callable[[], None] | None = None
        self.idn: str | None = None                 # the first identity it gave
        self.reconnects = 0
        self._broken_since: float | None = None     # clock time the link failed (None: up)
        self._unproved_since: float | None = None   # reconnected for a stop, not answered yet
        # Why the controller cannot be trusted any more (a reconnection that found it changed):
        # from then on only the safe stop goes to it.
        self.distrusted: str | None = None
        self._verifying = False
        self._stopping = False                      # in safe_stop: reconnect without proof

    # --- link ---------------------------------------------------------------------------------
    def open(self, timeout_s: float | None = None) -> None:
        import pyvisa

        from labkit.core.resource_names import BadResourceName, normalized
        t = self.timeout_s if timeout_s is None else timeout_s
        self._stale = False
        try:
            name = normalized(self.resource)
        except BadResourceName as e:
            raise TableError(str(e)) from None
        try:
            if self._rm is None:
                self._rm = pyvisa.ResourceManager(self.visa_library)
            self._inst = self._rm.open_resource(
                name, timeout=int(t * 1000), open_timeout=int(t * 1000),
                read_termination="\n" if self.framing == "gpib" else None, write_termination="\n")
        except Exception as e:  # pyvisa-py raises bare Exceptions on refused connections
            self._inst = None
            raise TableError(f"{self.resource}: cannot open the ACL3000 link: {e}") from e

    def close(self) -> None:
        inst, self._inst = self._inst, None
        if inst is not None:
            try:
                inst.close()
            except Exception:
                pass

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def _link(self) -> _VisaLink:
        if self._inst is None:
            raise TableError(f"{self.resource}: link is not open")
        return self._inst

    def _write(self, line: str) -> None:
        inst = self._link()
        self.sent.append(line)
        if len(self.sent) > 2 * SENT_KEEP:   # telemetry sends ~10 lines a second: keep the latest
            del self.sent[:-SENT_KEEP]
        try:
            inst.write_raw((line + "\n").encode("ascii"))
        except Exception as e:
            raise LinkLost(f"{self.resource}: writing {line!r} failed: {e}") from e

    # how long the first TCP reply waits for an uncounted terminator (once per driver)
    TRAILER_PROBE_S = 0.05

    def _read(self, line: str, count: int | None = None) -> bytes:
        import pyvisa
        try:
            inst = self._link()     # inside: a closed link is a lost one here
            data = inst.read_raw() if count is None else inst.read_bytes(count)
        except pyvisa.errors.VisaIOError as e:
            if e.error_code == pyvisa.constants.StatusCode.error_timeout:
                # A late reply must not be taken for the next line's: reconnect before the next one.
                self._stale = self.framing == "tcp"
                raise _NoReply(f"{self.resource}: no reply to {line!r} within {self.timeout_s} s") from e
            raise LinkLost(f"{self.resource}: reading the reply to {line!r} failed: {e}") from e
        except Exception as e:
            raise LinkLost(f"{self.resource}: reading the reply to {line!r} failed: {e}") from e
        if count is not None and len(data) != count:
            raise LinkLost(f"{self.resource}: short reply to {line!r} ({len(data)} of {count} bytes)")
        return data

    def _garbled(self, line: str, raw: bytes, why: str) -> TableError:
        self._stale = self.framing == "tcp"   # the stream's alignment is lost: start afresh
        return TableError(f"{self.resource}: {why} in the reply to {line!r}: raw bytes {raw!r}")

    def _header(self, line: str, head: bytes) -> tuple[int, int]:
        """(code, length) from whichever byte order gives a plausible header; refuse if none."""
        readings = {}
        for order, fmt in (("little", "<iI"), ("big", ">iI")):
            code, n = struct.unpack(fmt, head)
            if n <= _MAX_REPLY and abs(code) <= _MAX_CODE:
                readings[order] = (code, n)
        if len(set(readings.values())) != 1:
            raise self._garbled(line, head, "no plausible (error code, length) header in either byte order")
        if len(readings) == 1:
            self.framing_seen.byteorder = next(iter(readings))
        return next(iter(readings.values()))

    def _probe_trailer(self, line: str) -> bytes:
        """After the first reply: a short read for a terminator the length did not count."""
        import pyvisa
        inst = self._link()
        saved, got = inst.timeout, b""
        try:
            inst.timeout = max(1, int(self.TRAILER_PROBE_S * 1000))
            while got in (b"", b"\r"):
                try:
                    got += inst.read_bytes(1)
                except pyvisa.errors.VisaIOError as e:
                    if e.error_code != pyvisa.constants.StatusCode.error_timeout:
                        raise LinkLost(f"{self.resource}: reading after the reply to {line!r} "
                                       f"failed: {e}") from e
                    break
        finally:
            inst.timeout = saved
        if got not in (b"", b"\x00", b"\r", b"\n", b"\r\n"):
            raise self._garbled(line, got, "unexpected bytes after the counted text")
        return got

    def _text(self, line: str, body: bytes, raw: bytes, ends) -> str:
        for end in ends:
            if body.endswith(end):
                body = body[:-len(end)]
                break
        if any(b < 0x20 or b > 0x7E for b in body):
            raise self._garbled(line, raw, "control or non-ASCII bytes")
        return body.decode("ascii").strip()

    def _read_tcp(self, line: str) -> tuple[int, str]:
        head = self._read(line, 8)
        code, n = self._header(line, head)
        body = self._read(line, n) if n else b""
        raw, seen = head + body, self.framing_seen
        if seen.trailer is None:     # once: is there a terminator after the counted text?
            seen.trailer = self._probe_trailer(line)
            raw += seen.trailer
        elif seen.trailer:
            extra = self._read(line, len(seen.trailer))
            raw += extra
            if extra != seen.trailer:
                raise self._garbled(line, raw, f"expected {seen.trailer!r} after the text")
        return code, self._text(line, body, raw, _COUNTED_ENDS)

    def _read_gpib(self, line: str) -> str:
        raw = self._read(line)
        data = raw.lstrip(b"\x00")           # a NUL the previous reply left after its LF
        if not data:                           # that NUL came alone (EOI): the reply follows
            raw += self._read(line)
            data = raw.lstrip(b"\x00")
        return self._text(line, data, raw, _GPIB_ENDS)

    def _transact(self, line: str, query: bool) -> str:
        """Write one line; the reply text (queries) or '' (commands); AclError on an error reply."""
        with self._lock:
            self._kick_if_due(line)
            if self.distrusted is not None and not self._stopping and not self._verifying:
                raise TableError(self.distrusted)       # nothing but a stop goes to it now
            if (self._stale or self._broken_since is not None) and not self._verifying:
                self._reconnect(line, prove=not self._stopping)
            try:
                reply = self._exchange(line, query)
                if self._unproved_since is not None:       # a stop's reconnection: it answers
                    self._back(self.clock.now() - self._unproved_since)
                    self._unproved_since = None
                if self.watchdog is not None and line in self.watchdog.disarm:
                    self.watchdog_armed = False     # the plan's stop lines disarmed it: no kicks
                return reply
            except LinkLost as e:
                self._link_failed(e)
                raise
            except TableError as e:
                if self._stale:           # no reply in time, or a garbled one: start afresh
                    self._link_failed(e)
                raise

    def _exchange(self, line: str, query: bool) -> str:
        self._write(line)
        if self.framing == "tcp":
            code, text = self._read_tcp(line)
            if code != 0:
                raise AclError(self.resource, line, code, text or self._error_text(code))
            return text
        if query:
            try:
                return self._read_gpib(line)
            except _NoReply:
                self._raise_queued(line)  # a refused query gets no reply: say why
                raise
        self._raise_queued(line)
        return ""

    # --- a link that fails, and comes back ----------------------------------------------------
    def _link_failed(self, err: Exception) -> None:
        if self._unproved_since is not None:        # reconnected, and failed again at once
            self._broken_since, self._unproved_since = self._unproved_since, None
        if self._broken_since is None:
            self._broken_since = self.clock.now()
            self._say(f"table link lost: {err}", "error")

    def _say(self, text: str, level: str) -> None:
        if self.on_link_event is not None:
            try:
                self.on_link_event(text, level)
            except Exception:  # noqa: BLE001 - a report must never break the link
                pass
        else:
            _log.warning("%s", text)

    def _back(self, gap_s: float) -> None:
        self.reconnects += 1
        self._say(f"table link back after {gap_s:.1f} s (reconnected, reconnection "
                  f"{self.reconnects})", "warning")

    def _reconnect(self, line: str, prove: bool = True) -> None:
        """A new connection before `line`, proved by `*IDN?` (the same controller) and, when
        `verify` is set, by what the controller holds. LinkLost when it cannot be made;
        TableError when another controller, or one that lost its state, answers. Not proved
        during a safe stop (`prove` False): the stop's own lines go at once, and the first
        that is answered says the link is back."""
        since = self._broken_since if self._broken_since is not None else self.clock.now()
        self._stale = False
        self.close()
        if not prove:
            try:
                self.open()
            except TableError as e:
                raise LinkLost(f"{self.resource}: reconnecting before {line!r} failed: {e}") from e
            self._broken_since, self._unproved_since = None, since
            return
        try:
            self.open()
            idn = self._exchange("*IDN?", query=True)
        except (LinkLost, TableError) as e:
            self._broken_since = since
            self.close()
            raise LinkLost(f"{self.resource}: the link is down since {self.clock.now() - since:.1f} s "
                           f"ago; reconnecting before {line!r} failed: {e}") from e
        self._broken_since = None
        gap = self.clock.now() - since
        if self.idn is not None and idn != self.idn:
            self.reconnects += 1
            self.distrusted = (f"{self.resource}: after reconnecting another controller answers "
                               f"({idn!r}, before {self.idn!r})")
            self._say(f"table link back after {gap:.1f} s, but another controller answers: "
                      f"{idn!r} (before: {self.idn!r})", "error")
            raise TableError(self.distrusted)
        self._back(gap)
        if self.verify is not None:
            self._verifying = True
            try:
                self.verify()
            except TableError as e:
                self.distrusted = str(e)        # sticky: every later line but a stop refused
                raise
            finally:
                self._verifying = False

    def _error_text(self, code: int) -> str:
        try:
            return self._transact(f":Query:Error? {code}", query=True).strip('"') or "(no text)"
        except Exception:
            return "(no text)"

    def _raise_queued(self, line: str) -> None:
        """GPIB framing: commands get no reply, so ask the error queue after each one."""
        reply = self._transact(":Query:Error?", query=True)
        code_text, _, text = reply.partition(",")
        try:
            code = int(code_text)
        except ValueError:
            raise TableError(f"{self.resource}: unexpected error-queue reply {reply!r}") from None
        if code != 0:
            raise AclError(self.resource, line, code, text.strip().strip('"'))

    def _command(self, lines: list[str]) -> None:
        for line in lines:
            self._transact(line, query=False)

    def _query(self, line: str) -> str:
        return self._transact(line, query=True)

    def _floats(self, line: str, count: int) -> list[float]:
        reply = self._query(line)
        try:
            vals = [float(v) for v in reply.replace(",", ";").split(";")]
        except ValueError:
            vals = []
        if len(vals) != count:
            raise TableError(f"{self.resource}: expected {count} numbers in reply to {line!r}, got {reply!r}")
        return vals

    # --- axes ---------------------------------------------------------------------------------
    def _number(self, axis: str) -> int:
        if axis not in self.axes:
            raise EnvelopeError(f"unknown axis {axis!r}; configured axes: {', '.join(self.axes)}")
        return self.axes[axis].number

    def _names(self, axes) -> list[str]:
        names = list(self.axes) if axes is None else [axes] if isinstance(axes, str) else list(axes)
        for a in names:
            self._number(a)
        return names

    # --- identity and the one command path --------------------------------------------------------
    def identify(self) -> str:
        idn = self._query("*IDN?")
        if self.idn is None:
            self.idn = idn
        return idn

    def query_axes(self) -> list[int]:
        reply = self._query(":Query:System?")
        try:
            n, *numbers = [int(float(v)) for v in reply.split(",")]
        except ValueError:
            raise TableError(f"{self.resource}: unexpected :Query:System? reply {reply!r}") from None
        return numbers or list(range(1, n + 1))

    def check_axes(self) -> None:
        """The station's axis numbers exist on this controller (asked, nothing commanded)."""
        present = self.query_axes()
        missing = [f"{a} (axis {c.number})" for a, c in self.axes.items() if c.number not in present]
        if missing:
            raise TableError(f"{self.resource}: controller has axes {present}; missing {', '.join(missing)}")

    def send(self, lines: Sequence[str]) -> None:
        """Exactly these command lines, in order: the driver's one way to command the table (a
        run sends its plan's lines, step by step). Stops at the first line refused (AclError)."""
        self._command(list(lines))

    def query(self, line: str) -> str:
        return self._query(line)

    # --- read-back ----------------------------------------------------------------------------
    def axis_states(self) -> dict[str, AxisState]:
        """Mode and interlock of every axis, one round trip."""
        names = list(self.axes)
        line = query_axis_state([self._number(a) for a in names])
        parts = [p.strip() for p in self._query(line).split(";")]
        k = len(names)
        if len(parts) != 2 * k:
            raise TableError(f"{self.resource}: unexpected reply to {line!r}: {';'.join(parts)!r}")
        return {a: AxisState(mode_of_reply(parts[i]), interlock_of_reply(parts[k + i]))
                for i, a in enumerate(names)}

    def read(self) -> TableState:
        """Position and rate of every axis in one round trip."""
        names, nums = list(self.axes), [c.number for c in self.axes.values()]
        line = ":Read:" + ";".join([f"Pos? {n}" for n in nums] + [f"Rate? {n}" for n in nums])
        vals = self._floats(line, 2 * len(nums))
        k = len(nums)
        return TableState(position_deg=dict(zip(names, vals[:k])), rate_dps=dict(zip(names, vals[k:])))

    def read_with_interlocks(self) -> tuple[TableState, dict[str, str]]:
        """Position, rate and interlock of every axis in one round trip (telemetry)."""
        state, parts = self._read_axes(("Int",))
        return state, {a: interlock_of_reply(x) for a, x in zip(self.axes, parts[0])}

    def read_full(self) -> tuple[TableState, dict[str, str], dict[str, str]]:
        """Position, rate, interlock and mode of every axis in one round trip (the guardian's
        own read-back: the modes say what the controller is doing, besides what it reads)."""
        state, (ints, modes) = self._read_axes(("Int", "Mode"))
        return (state, {a: interlock_of_reply(x) for a, x in zip(self.axes, ints)},
                {a: mode_of_reply(x) for a, x in zip(self.axes, modes)})

    def _read_axes(self, extra: tuple[str, ...]) -> tuple[TableState, list[list[str]]]:
        """One query line: every axis's position and rate, then each `extra` query per axis;
        the state, and the replies of each extra query in axis order."""
        names, nums = list(self.axes), [c.number for c in self.axes.values()]
        line = ":Read:" + ";".join([f"Pos? {n}" for n in nums] + [f"Rate? {n}" for n in nums])
        for q in extra:
            line += ";:" + ";".join(f"{q}? {n}" for n in nums)
        parts = [p.strip() for p in self._query(line).split(";")]
        k = len(nums)
        try:
            vals = [float(v) for v in parts[:2 * k]]
        except ValueError:
            vals = []
        if len(vals) != 2 * k or len(parts) != (2 + len(extra)) * k:
            raise TableError(f"{self.resource}: unexpected reply to {line!r}: {';'.join(parts)!r}")
        state = TableState(position_deg=dict(zip(names, vals[:k])),
                           rate_dps=dict(zip(names, vals[k:])))
        return state, [parts[(2 + i) * k:(3 + i) * k] for i in range(len(extra))]

    # --- limits -------------------------------------------------------------------------------
    def read_limits(self, overrides: Mapping[tuple, tuple] | None = None) -> LimitReadback:
        """What the controller holds for the station's axes, in the station's limit form; its
        `mismatches` say where that differs from the station (or, for an (axis, mode letter) in
        `overrides`, from the (rate, acceleration) a step set since)."""
        replies = [self._query(q) for q in limit_readback_queries(self.axes, self.limit_form)]
        return self.parse_limits(self.axes, replies, overrides)

    def parse_limits(self, limits, replies, overrides=None) -> LimitReadback:
        """Replies to `limit_readback_queries(limits)` against what the controller should hold."""
        try:
            return parse_limit_readback(limits, replies, self.limit_form, overrides)
        except ValueError as e:
            raise TableError(f"{self.resource}: limit read-back: {e}") from None

    # --- host-link watchdog (station configuration; none is documented for the ACL3000) --------
    def note_watchdog_armed(self) -> None:
        """The station's arm lines went out with the plan's start lines: from now on any
        transaction sends the kick line first when half a period has passed since the last, so
        the driver's own waits keep the watchdog fed and a host that stops talking lets it
        expire. Once the station's disarm lines have gone (the plan's safe-stop lines end with
        them), no kick follows."""
        self.watchdog_armed, self.watchdog_error = True, None
        self._kicked_at = self.clock.now()

    def _kick_if_due(self, line: str) -> None:
        """Under the link's lock, before `line`: the kick line when half a period has passed."""
        wd = self.watchdog
        if (wd is None or not self.watchdog_armed or line == wd.kick
                or self.clock.now() - self._kicked_at < wd.period_s / 2):
            return
        self._kicked_at = self.clock.now()
        try:
            self._transact(wd.kick, query=False)
        except TableError as e:
            # Never in the way of the line itself (it may be a stop): remember why, stop kicking.
            self.watchdog_armed = False
            self.watchdog_error = f"host-link watchdog kick failed: {e}"
            _log.warning("%s: %s", self.resource, self.watchdog_error)

    # --- waits (sleep on the clock: simulated seconds in simulation) ---------------------------
    def _check_interlocks(self, names, states, doing: str) -> None:
        for a, s in zip(names, states):
            st = interlock_of_reply(s)
            if st == "fault":
                raise TableFault(f"{self.resource}: {a} axis interlock went to Fault while {doing}")
            if st != "close":
                raise TableError(f"{self.resource}: {a} axis interlock is {st} while {doing}")

    def _pause(self, cancel) -> None:
        """One poll interval of clock time; a set `cancel` ends the wait at once."""
        if self.clock.wait(cancel, self.poll_s):
            raise Cancelled()

    def wait_in_position(self, axes: Sequence[str] | None = None, timeout_s: float = 60.0,
                         cancel=None) -> None:
        """Until every axis named (all when None) has finished its profile and sits on its
        demand at rest."""
        names = self._names(axes)
        nums, k = [self._number(a) for a in names], len(names)
        # interlocks, modes, demands, positions, rates (and profile-complete bits) in one round trip
        line = (":" + ";".join(f"Int? {n}" for n in nums) + ";:" + ";".join(f"Mode? {n}" for n in nums)
                + ";:Dem:" + ";".join(f"Pos? {n}" for n in nums)
                + ";:Read:" + ";".join([f"Pos? {n}" for n in nums] + [f"Rate? {n}" for n in nums]))
        if self.use_status_bits:
            line += ";:Stat:" + ";".join(f"CSR? A{n}DYN,{POSITION_COMPLETE_BIT}" for n in nums)
        deadline = self.clock.now() + timeout_s
        while True:
            parts = [p.strip() for p in self._query(line).split(";")]
            if len(parts) != (6 if self.use_status_bits else 5) * k:
                raise TableError(f"{self.resource}: unexpected reply to {line!r}: {';'.join(parts)!r}")
            self._check_interlocks(names, parts[:k], "waiting for position")
            modes = [mode_of_reply(m) for m in parts[k:2 * k]]
            try:
                dem, pos, rate = ([float(x) for x in parts[i * k:(i + 1) * k]] for i in (2, 3, 4))
                bits = [int(float(x)) for x in parts[5 * k:6 * k]] if self.use_status_bits else [1] * k
            except ValueError:
                raise TableError(f"{self.resource}: unexpected reply to {line!r}: "
                                 f"{';'.join(parts)!r}") from None
            pending = []
            for i, a in enumerate(names):
                if modes[i] in ("rate", "synthesis", "arate"):
                    raise TableError(f"{self.resource}: {a} axis is in {modes[i]} mode, "
                                     "not holding a position")
                err = pos[i] - dem[i]
                err = wrap_deg(err) if self.axes[a].continuous else err
                held = modes[i] != "position" or abs(err) <= self.position_tol_deg
                if not (bits[i] and held and abs(rate[i]) <= self.rate_tol_dps):
                    pending.append(f"{a} at {pos[i]:.4f} deg (demand {dem[i]:.4f}), {rate[i]:.4f} deg/s")
            if not pending:
                return
            if self.clock.now() >= deadline:
                raise TableError(f"{self.resource}: not in position after {timeout_s:.2f} s: "
                                 f"{'; '.join(pending)}")
            self._pause(cancel)

    def wait_rate_steady(self, axis: str, rate_dps: float, timeout_s: float = 60.0,
                         tol_dps: float | None = None, settle_s: float = 1.0,
                         cancel=None) -> None:
        """Until the read-back rate has stayed within tol of rate_dps for settle_s."""
        tol = self.rate_tol_dps if tol_dps is None else tol_dps
        n = self._number(axis)
        line = f":Int? {n};:Read:Rate? {n}"
        deadline, since = self.clock.now() + timeout_s, None
        while True:
            state, _, rate_text = self._query(line).partition(";")
            self._check_interlocks([axis], [state], f"waiting for {rate_dps} deg/s")
            try:
                rate = float(rate_text)
            except ValueError:
                raise TableError(f"{self.resource}: unexpected reply to {line!r}: {rate_text!r}") from None
            now = self.clock.now()
            if abs(rate - rate_dps) <= tol:
                since = now if since is None else since
                if now - since >= settle_s:
                    return
            else:
                since = None
            if now >= deadline:
                raise TableError(f"{self.resource}: {axis} axis at {rate:.4f} deg/s, not steady at "
                                 f"{rate_dps} +- {tol} deg/s after {timeout_s:.2f} s")
            self._pause(cancel)

    def wait_at_rest(self, axes: Sequence[str], timeout_s: float = 60.0, cancel=None) -> None:
        """Until every named axis reads (almost) zero rate."""
        names = self._names(axes)
        deadline = self.clock.now() + timeout_s
        while True:
            st = self.read()
            moving = [f"{a} at {st.rate_dps[a]:.4f} deg/s" for a in names
                      if abs(st.rate_dps[a]) > self.rate_tol_dps]
            if not moving:
                return
            if self.clock.now() >= deadline:
                raise TableFault(f"{self.resource}: not at rest after {timeout_s:.2f} s: "
                                 f"{'; '.join(moving)}")
            self._pause(cancel)

    # --- safe stop ----------------------------------------------------------------------------
    def safe_stop(self, lines: Sequence[str] | None = None, attempts: int = 2) -> SafeStopReport:
        """Mode off, interlocks open, lockout off, then mode and interlock read back on every
        axis; the whole sequence is tried again while the read-back shows an axis not off and
        open. Every line is tried whatever the previous one did. Never raises."""
        nums = [c.number for c in self.axes.values()]
        lines = list(lines) if lines is not None else commands_safe_stop(nums)
        sent: list[tuple[str, str]] = []
        states: dict = {}
        saved, reopened = self.timeout_s, False
        verify, self.verify = self.verify, None     # the stop goes whatever the controller holds
        self._stopping = True
        n = 0
        try:
            self.timeout_s = self.safe_timeout_s
            for n in range(1, attempts + 1):
                if self._inst is None and self._broken_since is None:
                    try:
                        self.open(self.safe_timeout_s)
                    except BaseException as e:  # noqa: BLE001 - best effort, report and go on
                        sent.append((f"open {self.resource}", f"failed: {e}"))
                        continue
                self._set_timeout(self.safe_timeout_s)
                for line in lines:
                    for attempt in (1, 2):
                        try:
                            self._transact(line, query=False)
                            sent.append((line, "ok"))
                            break
                        except BaseException as e:  # noqa: BLE001 - a stop must try every step
                            if attempt == 1 and not reopened and isinstance(e, (LinkLost, TableError)) \
                                    and not isinstance(e, AclError):
                                reopened = True
                                if self._reopen():
                                    continue
                            sent.append((line, f"failed: {e}"))
                            break
                try:
                    states = self.axis_states()
                except BaseException as e:  # noqa: BLE001
                    sent.append(("read back mode and interlocks", f"failed: {e}"))
                    states = {}
                report = SafeStopReport(tuple(sent), states, n)
                if report.confirmed:
                    return report
        except BaseException as e:  # noqa: BLE001
            sent.append(("safe stop", f"failed: {e}"))
        finally:
            self.timeout_s = saved
            self._set_timeout(saved)
            self.verify = verify
            self._stopping = False
        return SafeStopReport(tuple(sent), states, n)

    def _set_timeout(self, t_s: float) -> None:
        try:
            if self._inst is not None:
                self._inst.timeout = int(t_s * 1000)
        except Exception:
            pass

    def _reopen(self) -> bool:
        """A new connection for the safe stop (said like any reconnection; nothing verified:
        the stop goes whatever the controller holds)."""
        try:
            if self._broken_since is None and self._unproved_since is None:
                self._broken_since = self.clock.now()
            self._reconnect("the safe stop", prove=False)
            self._set_timeout(self.safe_timeout_s)
            return True
        except Exception:
            return False
