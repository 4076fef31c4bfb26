"""A look at a table before anything is sent to it: each axis's mode, interlock and rate, and
whether anyone living owns it. Every command that connects to a table looks first (`labkit run`,
even one that is about to refuse for another reason; `labkit station check`; `labkit stop`), so a
table left live by a run that died with its guardian is never met in silence.

A live table (an axis with its interlock closed, or turning) whose lock nobody living holds is
recorded in the lab's table log (`$LABKIT_HOME/table-events.jsonl`, one JSON object a line) and,
by `run` and `stop`, brought to the safe state and read back.
"""
from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labkit.core.axes import AXES
from labkit.core.errors import LabkitError

LIVE_RATE_DPS = 1e-3  # an axis reading more than this is moving
TABLE_LOG = "table-events.jsonl"
# A table found live is stopped again and again (growing pauses) this long before a command
# says it is not safe; `labkit stop` tries until it is, or until it is given up by hand.
FOUND_LIVE_PATIENCE_S = 10.0


def labkit_home() -> Path:
    return Path(os.environ.get("LABKIT_HOME") or Path.home() / ".labkit")


@dataclass
class TableLook:
    resource: str
    idn: str | None = None
    states: dict = field(default_factory=dict)        # axis -> AxisState
    rates_dps: dict = field(default_factory=dict)
    positions_deg: dict = field(default_factory=dict)
    live: list = field(default_factory=list)         # one description per live axis
    stop: Any = None                                  # SafeStopReport, if it was stopped
    error: str | None = None                          # the look itself failed

    @property
    def is_live(self) -> bool:
        return bool(self.live)

    def summary(self) -> str:
        return "; ".join(self.live) if self.live else "every axis off, open and at rest"


def look(table) -> TableLook:
    """Mode, interlock, position and rate of every axis: two queries, nothing commanded."""
    out = TableLook(table.resource)
    out.states = table.axis_states()
    st = table.read()
    out.rates_dps, out.positions_deg = dict(st.rate_dps), dict(st.position_deg)
    out.live = [f"{a} axis interlock {out.states[a].interlock}, mode {out.states[a].mode}, "
                f"{st.rate_dps[a]:+.3f} deg/s" for a in AXES
                if out.states[a].interlock == "close" or abs(st.rate_dps[a]) > LIVE_RATE_DPS]
    return out


def make_safe(table, lines, found: TableLook, clock=None,
              patience_s: float | None = FOUND_LIVE_PATIENCE_S, on_attempt=None) -> TableLook:
    """The safe-stop lines and the read-back, again until confirmed or `patience_s` (None: for
    ever) of the clock's time have passed, into `found.stop`."""
    from labkit.core.clock import RealClock
    from labkit.instruments.stopping import stop_until_confirmed

    found.stop = stop_until_confirmed(table, lines, clock or RealClock(), patience_s=patience_s,
                                      on_attempt=on_attempt)
    return found


def record(event: str, found: TableLook, command: str, **extra) -> Path | None:
    """One line in the lab's table log; None (and nothing raised) when it cannot be written."""
    stop = found.stop
    doc = {"utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "event": event,
           "command": command, "pid": os.getpid(), "host": socket.gethostname(),
           "resource": found.resource, "idn": found.idn, "live": found.live,
           "states": {a: {"mode": s.mode, "interlock": s.interlock} for a, s in found.states.items()},
           "rates_dps": found.rates_dps,
           "safe_stop": None if stop is None else {
               "confirmed": stop.confirmed, "summary": stop.summary(), "attempts": stop.attempts,
               "lines": [list(x) for x in stop.lines]}, **extra}
    path = labkit_home() / TABLE_LOG
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(doc) + "\n")
        return path
    except OSError:
        return None


class TableLive(LabkitError):
    """A table was found live and could not be made safe."""


@dataclass
class StationLook:
    """What `look_at_station_table` found and did."""

    look: TableLook
    owner: dict | None = None        # a living labkit process that holds the table: not touched
    log: Path | None = None          # where a live table was recorded

    @property
    def live_unowned(self) -> bool:
        return self.owner is None and self.look.is_live

    def first_line(self) -> str | None:
        """The line a live table with no owner gets, first of all."""
        if not self.live_unowned:
            return None
        stop = self.look.stop
        done = ("" if stop is None else
                f"; brought to the safe state: {stop.summary()} (read back)" if stop.confirmed
                else f"; the safe stop was NOT confirmed: {stop.summary()}")
        return (f"TABLE LIVE WITH NO OWNER at {self.look.resource}: {self.look.summary()}{done}"
                + ("" if stop is not None else "; `labkit stop` brings it to the safe state"))


def look_at_station_table(station, resource: str, command: str, *, stop: bool,
                          force: bool = False, patience_s: float | None = FOUND_LIVE_PATIENCE_S,
                          on_attempt=None) -> StationLook:
    """A look at the station's table from a command that is not a run: its lock taken (a table
    held by a living labkit process is not touched, unless `force`: `labkit stop`), `*IDN?`,
    the controller's identity lock, each axis's state; a live table recorded in the lab's table
    log and, with `stop`, brought to the safe state and read back (tried again for `patience_s`;
    the locks held all the while). TableError when it cannot be reached."""
    from labkit.core.clock import RealClock
    from labkit.instruments import locks
    from labkit.instruments.locks import DeviceBusy
    from labkit.procedure.bench import open_table
    from labkit.procedure.plan import safe_stop_lines

    holder = {"command": command}
    held, owner = [], None
    try:
        try:
            held.append(locks.acquire("table", resource, holder))
        except DeviceBusy:
            owner = locks.held_by("table", resource) or {"pid": "?"}
            if not force:
                return StationLook(TableLook(resource), owner)
        table = open_table(station, resource, RealClock())
        try:
            found = TableLook(resource)
            found.idn = table.identify()
            if owner is None:
                ident = locks.identity_address(found.idn)
                try:
                    held.append(locks.acquire("table-idn", ident, holder,
                                              touched="only *IDN? was sent to it"))
                except DeviceBusy:
                    owner = locks.held_by("table-idn", ident) or {"pid": "?"}
                    if not force:
                        return StationLook(found, owner)
            look_ = look(table)
            look_.idn = found.idn
            if (stop and look_.is_live) or (force and stop):
                make_safe(table, safe_stop_lines(station), look_, patience_s=patience_s,
                          on_attempt=on_attempt)
        finally:
            table.close()
        out = StationLook(look_, owner)
        if force and stop:
            out.log = record("stopped by hand", look_, command, owner=owner)
        elif look_.is_live and owner is None:
            out.log = record("found live, no owner", look_, command)
        return out
    finally:
        for lock in held:
            lock.release()
