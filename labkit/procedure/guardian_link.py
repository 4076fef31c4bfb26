"""The run's side of its guardian (labkit.instruments.guardian): started early so its start-up
overlaps the run's; told to connect once the run will use the table; handed the instrument
locks; then heartbeats both ways for as long as the run owns the table.

The run tells it the step it is in and forwards every telemetry read with its heartbeat; it
hears the guardian's heartbeat and, if the guardian stops the table, why. A guardian that goes
quiet (dead, or frozen) or trips ends the run: `problem` says why, and the engine stops the
table itself before any further command (`check`).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from labkit.core.clock import next_on_grid
from labkit.core.errors import LabkitError, TableError
from labkit.instruments.guardian_wire import HEARTBEAT_TIMEOUT_S, pair

HEARTBEAT_WALL_S = 0.25      # the run's heartbeat on wall clocks; in virtual time the 0.5 s grid
HEARTBEAT_VIRTUAL_S = 0.5
READY_WALL_S = 30.0          # the guardian's connection, proved by *IDN?


class GuardianTripped(LabkitError):
    """The guardian stopped the table."""


class GuardianLost(LabkitError):
    """The guardian is gone: the run stops the table and ends."""


class Guardian:
    resource: str                 # the controller it watches

    def __init__(self, proc, wire, resource: str):
        self.proc, self.wire, self.resource = proc, wire, resource
        self.pid = proc.pid
        self.idn: str | None = None
        self.problem: LabkitError | None = None    # why the run must end, once known
        self.stopped: dict | None = None           # its stop's outcome, when it tripped
        self.on_problem = None                     # called (any thread) when problem is set
        self.on_warning = None                     # called (any thread) with what it says
        self._reads: list = []
        self._reads_lock = threading.Lock()
        self._last_hb_s: float | None = None
        self._clock: Any = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.said_bye = False

    @classmethod
    def spawn(cls, station, resource, plan, out: Path, sims, held, clock) -> "Guardian":
        """Start the process and send it what it watches by; it connects on `open`."""
        wire, theirs = pair()
        fds = [theirs.fileno()] + [lock.fd for lock in held]
        if sims is not None and sims.stdin_fd is not None:
            fds.append(sims.stdin_fd)             # the simulators live as long as we both do
        proc = subprocess.Popen([sys.executable, "-m", "labkit.instruments.guardian", "--fd",
                                 str(theirs.fileno())], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, start_new_session=True, pass_fds=fds)
        theirs.close()
        framing = "tcp" if station.is_simulated_table else station.table.framing
        wire.send({
            "resource": resource, "framing": framing,
            "tcp_length_byteorder": station.table.tcp_length_byteorder,
            "axes": {a: lim.model_dump() for a, lim in station.axis_configs().items()},
            "safe_stop_lines": list(plan.safe_stop_acl), "run_pid": os.getpid(),
            "sessions_dir": str(out), "clock": clock_info(clock, sims),
            "expectations": [e.to_dict() for e in plan.expectations]})
        g = cls(proc, wire, resource)
        g._clock = clock
        return g

    def open(self) -> None:
        """The run will use the table: the guardian connects to it (wait_ready says it did)."""
        self.wire.send({"op": "open"})

    def hand_lock(self, lock) -> None:
        """A lock taken after the guardian started (the controller's identity): it holds it too."""
        self.wire.send({"op": "lock", "kind": lock.kind}, fds=(lock.fd,))

    def wait_ready(self) -> None:
        msg = _recv_within(self.wire, READY_WALL_S)
        if msg is None or msg.get("op") != "ready" or not msg.get("ok"):
            why = (msg or {}).get("error") or "no answer"
            self.proc.kill()
            raise TableError(f"{self.resource}: the guardian could not open its own connection "
                             f"to the controller ({why}), and a run does not start without it. "
                             "A controller that serves one connection at a time refuses a "
                             "second one: set `table.guardian: none` in the station to run "
                             "without a guardian (a killed run then leaves the table as it is, "
                             "and the next run or `labkit stop` makes it safe)")
        self.idn = msg.get("idn")
        # Both ends count from here on, and everything it says is read at once: in virtual time
        # the world waits for a message on its way.
        self.wire.count_on(self._clock)
        self._spawn_thread(self._listen, "guardian-listener")

    def tell_session(self, path) -> None:
        self.wire.send({"op": "session", "path": str(path)})

    # -- while the run owns the table -----------------------------------------------------------
    def start(self, clock) -> None:
        """Heartbeats both ways from now on."""
        self._clock = clock
        self._last_hb_s = clock.now()
        self._spawn_thread(self._beat, "guardian-heartbeat")

    def _spawn_thread(self, target, name: str) -> None:
        th = threading.Thread(target=target, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def watch(self) -> None:
        self.wire.send({"op": "watch", "step": -1})

    def step(self, index: int) -> None:
        self.wire.send({"op": "step", "step": index})

    def forward(self, t_s: float, reads: dict, step: int | None, took_s: float = 0.0) -> None:
        """A telemetry read (at session time t_s, held to step `step` of the plan, its round
        trip `took_s` long), sent with the next heartbeat."""
        if step is None:
            return
        with self._reads_lock:
            self._reads.append([t_s, step, took_s, {a: [r.position_deg, r.rate_dps, r.interlock]
                                                    for a, r in reads.items()}])

    def stopping(self) -> None:
        """The run is stopping the table itself: no more judging of the motion."""
        self.wire.send({"op": "stopping"})

    def check(self) -> None:
        """Before every command: raise if the run must end (the guardian tripped or is gone),
        its silence measured now, not only when the heartbeat thread last looked (a run that
        was frozen may get here first)."""
        self._look_at_silence()
        if self.problem is not None:
            raise self.problem

    def _timeout_s(self) -> float:
        clock = self._clock
        speed = getattr(clock, "speed", None) or 1.0
        return HEARTBEAT_TIMEOUT_S * (1.0 if clock.virtual else max(1.0, speed))

    def _look_at_silence(self) -> None:
        last = self._last_hb_s
        if self.problem is not None or last is None or self._clock is None:
            return
        now = self._clock.now()
        if now - last >= self._timeout_s() - 1e-6 and self.wire.settled():
            if self._last_hb_s != last or self.problem is not None:
                return                     # it spoke meanwhile (a run that was frozen)
            self._set_problem(GuardianLost(
                f"the guardian (pid {self.pid}) has not answered for {now - last:.1f} s "
                "(frozen or dead); the run stops the table itself"))

    def _set_problem(self, problem: LabkitError) -> None:
        if self.problem is None:
            self.problem = problem
            if self.on_problem is not None:
                self.on_problem()

    def _beat(self) -> None:
        clock = self._clock
        virtual = clock.virtual
        with clock.participant("guardian-heartbeat"):
            while not self._stop.is_set():
                now = clock.now()
                with self._reads_lock:
                    reads, self._reads = self._reads, []
                self.wire.send({"op": "hb", "t": now, "reads": reads})
                self._look_at_silence()
                nxt = (next_on_grid(now, HEARTBEAT_VIRTUAL_S) if virtual
                       else now + HEARTBEAT_WALL_S)
                clock.wait(self._stop, nxt - now)

    def _listen(self) -> None:
        while True:
            msg = self.wire.recv()
            if msg is None:
                if not self.said_bye and not self._stop.is_set():
                    self._set_problem(GuardianLost(
                        f"the guardian (pid {self.pid}) died; the run stops the table itself"))
                return
            op = msg.get("op")
            if op == "hb":
                self._last_hb_s = float(msg["t"])
            elif op == "trip":
                self._set_problem(GuardianTripped(f"the guardian (pid {self.pid}) stopped the "
                                                  f"table: {msg.get('reason')}"))
            elif op == "stopped":
                self.stopped = msg
            elif op == "warn" and self.on_warning is not None:
                self.on_warning(str(msg.get("text", "")), "warning")

    def _halt_threads(self) -> None:
        """The heartbeat ends; the listener ends with the line (it reads end-of-file)."""
        self._stop.set()
        for th in self._threads:
            if th.name == "guardian-heartbeat" and th is not threading.current_thread():
                th.join(timeout=2.0)

    # -- the end ----------------------------------------------------------------------------------
    def dismiss(self) -> None:
        """The run ended with the table safe (or never commanded it): the guardian leaves."""
        self.said_bye = True
        self.wire.send({"op": "bye"})             # first: no silence it could take for a death
        self._halt_threads()
        self.wire.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def hand_over(self, reason: str) -> None:
        """The run could not confirm its stop: the guardian keeps trying, for as long as it
        takes, holding the locks; the run may end."""
        self.wire.send({"op": "takeover", "reason": reason})
        self.release()

    def release(self) -> None:
        """Leave without goodbye: the guardian stops the table on its own connection."""
        self._halt_threads()
        self.wire.close()

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None and not isinstance(self.problem, GuardianLost)


def clock_info(clock, sims) -> dict:
    """How the guardian keeps the run's clock: the simulators' lockstep hub, or the same wall
    clock (a shared origin on the host's monotonic clock)."""
    if sims is not None and sims.virtual:
        return dict(sims.clock_info)
    return {"kind": "wall", "speed": getattr(clock, "speed", 1.0) or 1.0,
            "t0_mono_s": clock.t0_mono_s}


def _recv_within(wire, timeout_s: float) -> dict | None:
    box: list = []
    th = threading.Thread(target=lambda: box.append(wire.recv()), daemon=True)
    th.start()
    th.join(timeout_s)
    return box[0] if box else None


def read_sidecar(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
