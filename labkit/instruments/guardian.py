"""The guardian: the safety monitor of a `labkit run`, a process of its own with a connection of
its own to the controller.

The run starts it before the first command, in its own session and process group (a closed
terminal or a signal to the run's group does not reach it; it ignores SIGINT, SIGTERM, SIGHUP
and SIGQUIT), joined to the run by a socket pair only the two hold (guardian_wire). Once the run
says "open" it connects to the controller and proves it with `*IDN?`; it is handed the run's
instrument locks, so no other run can take the table before it is safe.

Then it watches, on the run's clock (virtual time on the simulators): every read-back the run's
telemetry makes (forwarded with the run's heartbeats) and its own, every READ_PERIOD_S on its
own link, are held to what the plan allows in the step the run says it is in
(labkit.instruments.monitor). It stops the table when the run's heartbeat stops (dead, or
frozen: a missed second), when the table does what the plan does not allow, or when the run
hands the table over because its own stop was not confirmed. It says why: to the run (which
records it and ends), on the console, and beside the session (`.labkit/<session>.guardian.json`).
Its stop is tried again, with a growing pause, until the read-back confirms it; it leaves only
then, or when the run ends with the table safe and says goodbye.

It heartbeats the run too: a run whose guardian is gone stops the table and ends.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from labkit.core.axes import AxisLimits
from labkit.core.clock import next_on_grid, wake_event
from labkit.instruments.guardian_wire import HEARTBEAT_TIMEOUT_S, Wire
from labkit.instruments.monitor import AxisRead, StepExpect, check

READ_PERIOD_S = {"virtual": 0.5, "tcp": 0.25, "gpib": 0.5}   # its own reads (GPIB: ~0.1 s each)
HEARTBEAT_S = 0.25           # how often it tells the run it is there (wall clocks)
SAY_EVERY_S = 5.0            # while its stop is not confirmed: console and sidecar this often
LIVE_DPS = 1e-3              # an axis reading more than this is moving


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(1e3 * (t % 1)):03d}Z"


def _sidecar(session: str | None, fallback_dir: str) -> Path:
    if session:
        p = Path(session)
        return p.parent / ".labkit" / f"{p.stem}.guardian.json"
    return Path(fallback_dir) / ".labkit" / f"guardian-{os.getpid()}.json"


class _Heard:
    """What the run has said, kept by the reader thread for the watching loop."""

    def __init__(self, wake):
        self.wake = wake
        self.lock = threading.Lock()
        self.session: str | None = None
        self.watching = False
        self.stopping = False
        self.step = -1
        self.last_hb_s: float | None = None
        self.reads: list = []                # (t_s, {axis: AxisRead}) forwarded, not yet held
        self.takeover: str | None = None
        self.bye = False
        self.gone = False                    # end of file without a goodbye
        self.fds: list[int] = []


class Guardian:
    def __init__(self, wire: Wire, cfg: dict):
        from labkit.instruments.acutrol import Acl3000

        self.wire, self.cfg = wire, cfg
        axes = {k: AxisLimits(**v) for k, v in cfg["axes"].items()}
        # Short timeouts: a slow or stalled link must not keep it from hearing the run.
        self.table = Acl3000(cfg["resource"], framing=cfg["framing"], axes=axes,
                             tcp_length_byteorder=cfg.get("tcp_length_byteorder", "little"),
                             timeout_s=0.5, safe_timeout_s=0.5)
        self.lines = list(cfg["safe_stop_lines"])
        self.expect = {int(d["index"]): StepExpect.from_dict(d) for d in cfg.get("expectations", ())}
        self.clock: Any = None
        self.heard = _Heard(threading.Event())     # its wake made on the clock in listen()
        self.doc: dict = {}
        self._said_at = -1e9
        self._attempts_before = 0     # attempts of the stops already confirmed
        self._previous: dict = {}          # source -> (step, t_s, read, took_s) of its last
        self._own_failures = 0
        self._done = threading.Event()
        self.last_read: tuple | None = None  # (t_s, read) of its own latest read-back

    # -- set-up ------------------------------------------------------------------------------
    def connect(self) -> bool:
        try:
            self.table.open()
            idn = self.table.identify()
        except Exception as e:  # noqa: BLE001 - say why on the line the run reads
            self.wire.send({"op": "ready", "ok": False, "error": str(e)})
            return False
        self.clock = _make_clock(self.cfg["clock"])
        self.table.clock = self.clock
        self.table.on_link_event = lambda text, level: self._say(text)
        self.wire.send({"op": "ready", "ok": True, "idn": idn, "pid": os.getpid()})
        self.wire.count_on(self.clock)         # both ends count from here on
        return True

    def listen(self) -> None:
        self.heard.wake = wake_event(self.clock)
        threading.Thread(target=self._read_run, name="guardian-reader", daemon=True).start()

    def _read_run(self) -> None:
        h = self.heard
        while True:
            msg = self.wire.recv()
            with h.lock:
                h.fds += self.wire.take_fds()
                if msg is None:
                    h.gone = not h.bye
                    h.wake.set()
                    return
                op = msg.get("op")
                if op == "hb":
                    h.last_hb_s = float(msg["t"])
                    h.reads += [(float(t), int(k), float(u),
                                 {a: AxisRead(*v) for a, v in r.items()})
                                for t, k, u, r in msg.get("reads", ())]
                elif op == "session":
                    h.session = msg["path"]
                elif op == "watch":
                    h.watching, h.step = True, int(msg.get("step", -1))
                elif op == "step":
                    h.step = int(msg["step"])
                elif op == "stopping":
                    h.stopping = True
                elif op == "takeover":
                    h.takeover = str(msg.get("reason", "the run handed the table over"))
                    h.wake.set()
                elif op == "bye":
                    h.bye = True
                    h.wake.set()

    # -- watching ----------------------------------------------------------------------------
    def watch(self) -> int:
        clock, h = self.clock, self.heard
        virtual = clock.virtual
        period = READ_PERIOD_S["virtual" if virtual else self.cfg["framing"]]
        tick = period if virtual else min(period, HEARTBEAT_S)
        if not virtual:                   # its heartbeat never waits on a slow table link
            threading.Thread(target=self._beat, name="guardian-heartbeat", daemon=True).start()
        # This thread is the clock's first participant (it made the clock): in virtual time the
        # world waits for it as for the run.
        next_read = clock.now()
        while True:
            h.wake.clear()                # before looking: a word that comes after wakes us
            now = clock.now()
            reason = self._reason(now, next_read <= now + 1e-9)
            if reason is None and h.bye:
                return 0
            if reason is not None:
                return self._stop(reason)
            if next_read <= now + 1e-9:
                next_read = next_on_grid(now, period) if virtual else now + period
            if virtual:
                self.wire.send({"op": "hb", "t": now}, block=False)
            wake_at = next_on_grid(now, tick) if virtual else now + tick
            clock.wait(h.wake, min(wake_at, next_read) - now)

    def _beat(self) -> None:
        """On wall clocks: the heartbeat to the run, on a thread of its own."""
        while not self._done.is_set():
            self.wire.send({"op": "hb", "t": self.clock.now()}, block=False)
            self._done.wait(HEARTBEAT_S)

    def _timeout_s(self) -> float:
        """A run silent this long is gone: a second of the clock, and on a wall clock run
        faster than real time at least a second of the host's (a machine's pause is not a
        frozen run)."""
        speed = getattr(self.clock, "speed", None) or 1.0
        return HEARTBEAT_TIMEOUT_S * (1.0 if self.clock.virtual else max(1.0, speed))

    def _reason(self, now: float, read_due: bool) -> str | None:
        """Why the table must be stopped now (None: it need not)."""
        h = self.heard
        with h.lock:
            reads, h.reads = h.reads, []
            bye, gone, takeover = h.bye, h.gone, h.takeover
            watching, stopping, step, last = h.watching, h.stopping, h.step, h.last_hb_s
        if bye:
            return None
        if takeover is not None:
            return f"the run handed the table over: {takeover}"
        if gone:
            return "the labkit run process ended without closing the run"
        if last is not None and now - last >= self._timeout_s() - 1e-6 and self.wire.settled() \
                and h.last_hb_s == last:
            return (f"the run's heartbeat stopped {now - last:.1f} s ago (the run is frozen or "
                    "dead)")
        if not watching or stopping:
            return None
        # The run's reads, each against the step it was taken in; its own, against the step the
        # run last said and the next (whose lines may be on their way before its word is).
        for t, k, u, r in reads:
            bad = self._held("run", t, r, k, None, u)
            if bad:
                return f"the table is not doing what the plan commands (the run's telemetry): {bad}"
        if read_due:
            r, t_mid, took = self._own_read()
            if r is not None:
                bad = self._held("own", t_mid, r, step, step + 1, took)
                if bad:
                    return f"the table is not doing what the plan commands (its own read-back): {bad}"
        return None

    def _own_read(self) -> tuple:
        """(read, its mid time, its round trip) of the table on its own link; (None, ...) when
        it fails, and the run told once it has failed three times in a row (blind)."""
        t_ask = self.clock.now()
        try:
            st, locks, _ = self.table.read_full()
        except Exception as e:  # noqa: BLE001 - said below, and the run's heartbeat goes on
            self._own_failures += 1
            if self._own_failures == 3:
                self._warn_run(f"the guardian cannot read the table on its own link: {e}")
            return None, t_ask, 0.0
        if self._own_failures >= 3:
            self._warn_run("the guardian reads the table on its own link again")
        self._own_failures = 0
        t_got = self.clock.now()
        r = {a: AxisRead(st.position_deg[a], st.rate_dps[a], locks.get(a, "?"))
             for a in st.position_deg}
        self.last_read = (t_got, r)
        return r, 0.5 * (t_ask + t_got), t_got - t_ask

    def _warn_run(self, text: str) -> None:
        self._say(text)
        self.wire.send({"op": "warn", "text": text}, block=False)

    def _held(self, source: str, t: float, read: dict, k: int, k_next: int | None,
              took_s: float = 0.0) -> str | None:
        """The first thing step k (or, if given, step k_next) does not allow in `read`."""
        expect = self.expect.get(k)
        if expect is None:
            return None
        last = self._previous.get(source)
        previous = last[1:] if last is not None and last[0] == k else None  # not across steps
        self._previous[source] = (k, t, read, took_s)
        bad = check(expect, t, read, previous, took_s)
        nxt = self.expect.get(k_next) if k_next is not None else None
        if bad and nxt is not None and not check(nxt, t, read):
            return None
        return bad[0] if bad else None

    # -- stopping ----------------------------------------------------------------------------
    def _stop(self, reason: str) -> int:
        """The table stopped until the read-back confirms it; then held (its locks kept) until
        the run says goodbye or is gone. A run that hands the table over, or ends without a
        goodbye, has it stopped again (a run that woke may have sent a line before it heard);
        on a wall clock a table that goes live again is stopped again too."""
        clock, h = self.clock, self.heard
        t_lost, wall_lost = clock.now(), time.time()
        self.wire.send({"op": "trip", "reason": reason, "t": t_lost}, block=False)
        self._say(f"stopping the table: {reason}")
        self.doc = {"event": f"the guardian brought the table to its safe state: {reason}",
                    "reason": reason, "run_pid": self.cfg.get("run_pid"),
                    "guardian_pid": os.getpid(), "lost_utc": _utc(wall_lost),
                    "t_event_s": t_lost, "confirmed": False, "stops": 0}
        if self.last_read is not None:
            self.doc["table_last_read"] = _reads_doc(*self.last_read)
        with h.lock:
            gone_first = h.gone          # dead before this stop began: it sent nothing after
        self._stop_once(t_lost)
        handled_takeover = h.takeover
        # A frozen run keeps the world still: in virtual time the guardian need not keep its
        # clock going meanwhile (it joins it again if it must act).
        if clock.virtual and "heartbeat stopped" in reason:
            self._leave_clock()
        while True:
            with h.lock:
                bye, gone, takeover = h.bye, h.gone, h.takeover
            if bye:
                return 0
            if takeover is not None and takeover is not handled_takeover:
                handled_takeover = takeover
                self._stop_once(self._join_clock(), f"the run handed the table over: {takeover}")
                continue
            if gone:
                if not gone_first:
                    self._stop_once(self._join_clock(), "the run ended without closing the run")
                return 0
            if self.clock is not None and not self.clock.virtual:
                r, _, _ = self._own_read()
                if r is not None and any(x.interlock == "close" or abs(x.rate_dps) > LIVE_DPS
                                         for x in r.values()):
                    self._stop_once(self.clock.now(), "the table went live again")
                    continue
            h.wake.clear()
            if self.clock is None:
                h.wake.wait(HEARTBEAT_S)
            else:
                self.clock.wait(h.wake, READ_PERIOD_S.get(self.cfg["framing"], 0.5))

    def _stop_once(self, t_from: float, why: str | None = None) -> None:
        from labkit.instruments.stopping import stop_until_confirmed

        clock = self.clock
        if why is not None:
            self._say(f"stopping the table again: {why}")
            self.doc.setdefault("again", []).append(why)

        def attempt(report, total, elapsed):
            self._record(report, clock.now() - t_from, total, final=False)
            if clock.now() - self._said_at >= SAY_EVERY_S:
                self._said_at = clock.now()
                self._say(f"TABLE NOT CONFIRMED SAFE after {total} attempts over {elapsed:.0f} s: "
                          f"{report.summary()}; trying again (the lock is held meanwhile)")
            if clock.virtual:
                self.wire.send({"op": "hb", "t": clock.now()}, block=False)

        report = stop_until_confirmed(self.table, self.lines, clock, on_attempt=attempt)
        self.doc["stops"] = self.doc.get("stops", 0) + 1
        self._attempts_before += report.attempts
        self.doc["table_after"] = self._at_rest()
        self._record(report, clock.now() - t_from, report.attempts, final=True)
        self._say(f"table safe: {report.summary()} (read back, after {report.attempts} attempts)")
        self.wire.send({"op": "stopped", "confirmed": True, "summary": report.summary()},
                       block=False)

    def _at_rest(self, most_s: float = 10.0) -> dict | None:
        """The table once every axis has come to rest after the stop (the farthest a braking
        axis got), read a period apart; at most `most_s` of clock time."""
        clock, t_end = self.clock, self.clock.now() + most_s
        last = None
        while clock.now() <= t_end:
            r, _, _ = self._own_read()
            if r is not None:
                last = _reads_doc(clock.now(), r)
                if all(abs(x.rate_dps) <= LIVE_DPS for x in r.values()):
                    return last
            clock.sleep(0.1)
        return last

    def _leave_clock(self) -> None:
        self.wire.count_on(None)
        self.clock.close()
        self.clock = None

    def _join_clock(self) -> float:
        """The clock again (virtual time: a new agent of the hub), its time now."""
        if self.clock is None:
            self.clock = _make_clock(self.cfg["clock"])
            self.table.clock = self.clock
        return self.clock.now()

    def _record(self, report, took_s: float, attempts: int, final: bool) -> None:
        h = self.heard
        self.doc.update({
            "safe_stop_s": round(took_s, 4), "confirmed": report.confirmed, "attempts": attempts,
            # every attempt of every stop (a stop made again after a handover adds its own)
            "attempts_all": self._attempts_before + (0 if final else attempts),
            "retrying": not report.confirmed, "final": final,
            "summary": ("table safe: " if report.confirmed else "TABLE NOT CONFIRMED SAFE: ")
            + report.summary(),
            "lines": [list(x) for x in report.lines],
            "states": {k: {"mode": v.mode, "interlock": v.interlock}
                       for k, v in report.states.items()}})
        out = _sidecar(h.session, self.cfg.get("sessions_dir", "."))
        if h.session and h.gone:   # the bytes the run set aside for its end record: it is gone
            out.with_name(f"{Path(h.session).stem}.end.json.reserve").unlink(missing_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self.doc, indent=1) + "\n", encoding="utf-8")
            os.replace(tmp, out)
        except OSError as e:
            self._say(f"could not write {out}: {e}")

    @staticmethod
    def _say(text: str) -> None:
        try:
            print(f"labkit guardian (pid {os.getpid()}): {text}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            pass              # the terminal is gone: the sidecar keeps it


def _reads_doc(t_s: float, reads: dict) -> dict:
    return {"t_s": t_s, "axes": {a: {"position_deg": r.position_deg, "rate_dps": r.rate_dps,
                                     "interlock": r.interlock} for a, r in reads.items()}}


def _make_clock(info: dict):
    from labkit.core.clock import LockstepClock, WallClock

    if info["kind"] == "lockstep":
        return LockstepClock(info["address"])
    return WallClock(speed=float(info.get("speed") or 1.0), t0_mono_s=float(info["t0_mono_s"]))


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m labkit.instruments.guardian")
    p.add_argument("--fd", type=int, required=True, help="the run's end of the socket pair")
    a = p.parse_args(argv)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_IGN)     # only the run's line moves us
    wire = Wire(socket.socket(fileno=a.fd))
    cfg = wire.recv()
    # Started early so that its interpreter's start-up overlaps the run's; the table is not
    # touched until the run has decided to use it (a line that ends first: nothing to guard).
    # Locks handed over meanwhile are held from then on (their descriptors stay open here).
    held = []
    msg = wire.recv() if cfg is not None else None
    while msg is not None and msg.get("op") == "lock":
        held += wire.take_fds()
        msg = wire.recv()
    if cfg is None or msg is None or msg.get("op") != "open":
        return 0
    held += wire.take_fds()
    g = Guardian(wire, cfg)
    if not g.connect():
        return 2
    g.listen()
    try:
        rc = g.watch()
    except ConnectionError as e:      # the simulated lab's clock is gone: so is its table
        g._say(f"the simulators ended ({e}); nothing left to stop")
        rc = 4
    g._done.set()
    g.table.close()
    # Its work is done and written: no teardown to sit through (a run may wait for this).
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
