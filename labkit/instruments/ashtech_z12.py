"""Ashtech Z-12 GPS receiver (driver kind `ashtech`): $PASHS set commands, $PASHQ queries, and the
periodic $PASHR,POS position line (fields: labkit.instruments.nmea_codec).

| command                       | reply                     | what it does                          |
|-------------------------------|---------------------------|---------------------------------------|
| $PASHS,NME,ALL,<port>,OFF     | $PASHR,ACK*3D / NAK*30    | every NMEA-style message off on port  |
| $PASHS,NME,PER,<period_s>     | ACK / NAK                 | output interval, 0.5 .. 999.5 s        |
| $PASHS,NME,<msg>,<port>,ON    | ACK / NAK                 | periodic POS (or GGA, GSA, RMC, ...)  |
| $PASHQ,POS                    | one $PASHR,POS            | ask for one position                  |
| $PASHQ,RID                    | $PASHR,RID,... (unconfirmed) | receiver id: optional, see `rid_query` |

The receiver's port letter and whether commands carry a '*cc' checksum are configuration (the
checksum is optional on commands, always present on responses). The unit of POS f12, the vertical
velocity, differs between Ashtech manuals: `vertical_velocity_unit` ('dm/s' or 'm/s').
"""
from __future__ import annotations

from typing import Sequence

import serial

from labkit.core.errors import GpsError, GpsTimeout
from labkit.instruments.gps_fix import EpochAssembler
from labkit.instruments.nmea_codec import sentence
from labkit.instruments.nmea_gps import NmeaGps
from labkit.instruments.protocols import GpsIdentity

PORT_LETTERS = ("A", "B", "C", "D")
PERIOD_MIN_S, PERIOD_MAX_S, PERIOD_STEP_S = 0.5, 999.5, 0.5


def period_text(period_s: float) -> str:
    """The NME,PER argument: half-second steps within 0.5 .. 999.5 s (0.5 needs the 2 Hz option)."""
    steps = period_s / PERIOD_STEP_S
    if not (PERIOD_MIN_S <= period_s <= PERIOD_MAX_S) or abs(steps - round(steps)) > 1e-9:
        raise ValueError(f"the Z-12 output period is {PERIOD_MIN_S:g} to {PERIOD_MAX_S:g} s in "
                         f"{PERIOD_STEP_S:g} s steps, got {period_s!r}")
    return f"{period_s:g}"


class AshtechZ12(NmeaGps):
    kind = "ashtech"

    def __init__(self, port: str, *, receiver_port: str = "A", command_checksum: bool = False,
                 rid_query: bool = True, period_s: float = 0.5, messages: Sequence[str] = ("POS",),
                 **kw):
        super().__init__(port, period_s=period_s, messages=messages, **kw)
        if receiver_port not in PORT_LETTERS:
            raise GpsError(f"{port}: receiver port must be one of {PORT_LETTERS}, got "
                           f"{receiver_port!r}")
        self.receiver_port, self.command_checksum, self.rid_query = (receiver_port,
                                                                     command_checksum, rid_query)

    def command_bytes(self, body: str) -> bytes:
        return sentence(body, self.command_checksum)

    # ---------------------------------------------------------------- commands
    def set(self, body: str) -> None:
        """Send one $PASHS command and wait for ACK; NAK is an error naming the command."""
        reply = self._exchange(body, ("ACK", "NAK"))
        if reply is None:
            raise GpsTimeout(f"{self.port}: no $PASHR,ACK or NAK to '${body}' within "
                             f"{self.timeout_s:g} s")
        if reply.kind == "NAK":
            raise GpsError(f"{self.port}: the receiver rejected '${body}' ($PASHR,NAK)")

    def configure(self, period_s: float, messages: Sequence[str]) -> None:
        """All messages off on our port, the output period, then each message on."""
        msgs = self._check_messages(messages)
        try:
            per = period_text(float(period_s))
        except ValueError as e:
            raise GpsError(f"{self.port}: {e}") from None
        p = self.receiver_port
        self.set(f"PASHS,NME,ALL,{p},OFF")
        self.set(f"PASHS,NME,PER,{per}")
        for m in msgs:
            self.set(f"PASHS,NME,{m},{p},ON")
        self.period_s, self.messages = float(period_s), msgs

    def query_position(self):
        """$PASHQ,POS -> the fix of one $PASHR,POS (has_fix False when none is computed)."""
        reply = self._exchange("PASHQ,POS", ("POS", "NAK"))
        if reply is None or reply.kind == "NAK":
            raise GpsTimeout(f"{self.port}: no $PASHR,POS answer to '$PASHQ,POS' within "
                             f"{self.timeout_s:g} s" if reply is None else
                             f"{self.port}: the receiver rejected '$PASHQ,POS' ($PASHR,NAK)")
        try:
            epochs = EpochAssembler(("POS",), self.vertical_velocity_unit).feed(reply, 0.0)
        except (ValueError, IndexError) as e:
            raise GpsError(f"{self.port}: unreadable $PASHR,POS ({e}): {reply.raw!r}") from e
        return epochs[0].fix

    def identify(self) -> GpsIdentity:
        """$PASHQ,RID when enabled and answered (its layout is unconfirmed: fields are kept as
        sent); the firmware from a queried POS line otherwise."""
        details: dict = {"receiver_port": self.receiver_port}
        model = firmware = ""
        if self.rid_query:
            rid = self._exchange("PASHQ,RID", ("RID", "NAK"))
            if rid is not None and rid.kind == "RID":
                details["rid"] = list(rid.fields)
                model = "".join(rid.fields[:2])
                firmware = rid.fields[2] if len(rid.fields) > 2 else ""
        if not firmware:
            fix = self.query_position()
            firmware = fix.firmware
            details["has_fix"] = fix.has_fix
        return GpsIdentity(self.kind, model=model or "Ashtech receiver", firmware=firmware,
                           details=details)

    # ---------------------------------------------------------------- plumbing
    def _exchange(self, body: str, kinds: tuple):
        """Write one command; read lines until a good one of `kinds` or timeout_s (clock
        seconds). Lines of a receiver still streaming are read past."""
        self._idle()
        ser = self._port()
        try:
            self._discard_input()
            self._write(self.command_bytes(body))
            return self._lines_until(self.timeout_s, lambda s: s.kind in kinds)
        except (serial.SerialException, OSError) as e:
            raise GpsError(f"{self.port}: read failed after '${body}' ({e})") from e
        finally:
            if self._ser is not None:
                ser.timeout = self.timeout_s
