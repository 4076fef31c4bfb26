"""The simulated world's clock in virtual time: the hub every process's LockstepClock talks to.

Time advances only when every connected process reports all its participants idle and no byte
is in flight on any simulated serial link (the host has read every byte the simulators wrote,
the simulators have processed every byte the host wrote, and no simulator holds output it could
not write yet). It then moves to the earliest deadline any participant waits for, tells every
process, and once each has acknowledged the new time lets the simulators produce what happened
up to that instant (`on_advance`): a byte never reaches a process before its time does.
A simulator whose instrument speaks unasked at instants of its own (a GPS receiver's epochs)
declares the next one (`set_event`): the hub stops there too, so the output leaves at its exact
instant however coarse the processes' own deadlines are.
The data of a run therefore depend on the seed and the plan only, never on machine load.

A process that stops answering because it is stopped (SIGSTOP, a debugger: its state in /proc
is T) is frozen: time goes on without it, as the world does for a frozen program, and its
links count no more until it runs again, when it is told the time it missed. A process that
leaves (a kill -9 among others) is dropped, and so are the links only it read: the processes
left (a run's guardian) go on in virtual time.
"""
from __future__ import annotations

import os
import select
import socket
import struct
import tempfile
import threading
import time
from dataclasses import dataclass, field

from labkit.core.clock import (MSG_ACK, MSG_BUSY, MSG_HELLO, MSG_IDLE, MSG_SIZE, MSG_TIME,
                               MSG_WRITTEN, PEER_LINKS, pack, recv_exact, unpack)

# All idle but bytes unaccounted for this long (wall seconds): a bookkeeping fault. Time moves
# on (a run must not hang on it) and the stall is counted, so tests can insist there were none.
STALL_WALL_S = 5.0
# A process the hub has waited on this long (wall seconds) is looked at: stopped, or just slow.
FREEZE_LOOK_WALL_S = 0.2


@dataclass
class _Agent:
    sock: socket.socket
    idle: bool = False
    acked: int = 0                                # the latest tick it has heard of
    deadline: float = float("inf")
    # link -> (tx, rx, closed, earliest silence watch) as the host counts
    links: dict = field(default_factory=dict)
    pid: int | None = None                        # the process (SO_PEERCRED)
    frozen: bool = False                          # stopped: time goes on without it


def _peer_pid(conn: socket.socket) -> int | None:
    try:
        pid, _, _ = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                        struct.calcsize("3i")))
        return pid
    except (OSError, AttributeError, struct.error):
        return None


def _stopped(pid: int | None) -> bool:
    """The process is stopped (SIGSTOP, SIGTSTP, a tracer): state T or t in /proc."""
    if pid is None:
        return False
    try:
        stat = open(f"/proc/{pid}/stat", encoding="ascii", errors="replace").read()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] in ("T", "t")


class HubClock:
    """What simulator objects see of the hub: the time."""

    virtual = True
    speed = None

    def __init__(self, hub: "LockstepHub"):
        self._hub = hub

    def now(self) -> float:
        return self._hub.t


class LockstepHub:
    def __init__(self, t0_s: float = 0.0):
        self.t = float(t0_s)
        # The time every process has acknowledged (the last one given to on_advance). `t` is the
        # time chosen: a command a simulator receives was sent at it, but output nobody asked
        # for must wait for on_advance, or it could reach a process still at the time before.
        self.t_released = self.t
        self.clock = HubClock(self)
        self.stalls = 0
        self.ticks = 0
        self._dir = tempfile.mkdtemp(prefix="labkit-clock-")
        self.address = os.path.join(self._dir, "clock.sock")
        self._srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._srv.bind(self.address)
        self._srv.listen(8)
        self._agents: dict[int, _Agent] = {}
        self._sim: dict[str, list] = {}            # link -> [tx written, rx processed, pending]
        self._events: dict[str, float] = {}        # simulator -> its next unasked output instant
        self._next_byte: dict[str, float] = {}     # link -> instant of its next byte, foreseen
        self._on_advance: list = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._r, self._w = os.pipe()               # wakes the loop when a simulator counts bytes
        self._unbalanced_since: float | None = None
        self._waiting_since: float | None = None    # wall time the hub began waiting on someone
        self._orphans: set = set()                 # links whose reading process is gone
        self._emit_pending = False
        self._thread = threading.Thread(target=self._loop, name="lockstep-hub", daemon=True)
        self._thread.start()

    # -- the simulators' side ----------------------------------------------------------------
    def on_advance(self, fn) -> None:
        """fn(t_s): produce everything up to t_s (called in the hub's thread, before any process
        hears of the new time)."""
        self._on_advance.append(fn)

    def set_event(self, name: str, t_s: float | None) -> None:
        """The next instant at which simulator `name` produces output nobody asked for (None or
        inf: none foreseen). Time advances to the earliest of these and the processes' deadlines;
        the simulator produces it in on_advance and declares the next one there."""
        with self._lock:
            if t_s is None or t_s == float("inf"):
                self._events.pop(name, None)
            else:
                self._events[name] = float(t_s)
        self._poke()

    def note_next_byte(self, link: str, t_s: float | None) -> None:
        """The instant of the next byte the simulator of `link` will write as time advances
        (None or inf: none foreseen). A process's silence watch on the link then costs no
        round while a byte is due before it. Declared before the simulator counts the bytes
        that changed it, so the hub never sees a balanced link with a stale foresight; a link
        never declared has none, and its watches stop the clock as plain deadlines do."""
        with self._lock:
            self._next_byte[link] = float("inf") if t_s is None else float(t_s)

    def note_sim_io(self, link: str, tx: int = 0, rx: int = 0, pending: int | None = None) -> None:
        with self._lock:
            c = self._sim.setdefault(link, [0, 0, 0])
            c[0] += tx
            c[1] += rx
            if pending is not None:
                c[2] = pending
        self._poke()

    def _poke(self) -> None:
        try:
            os.write(self._w, b"x")
        except OSError:
            pass

    # -- loop ---------------------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                socks = [self._srv] + [a.sock for a in self._agents.values()]
                r, _, _ = select.select(socks + [self._r], [], [], self._select_s())
                for s in r:
                    if s is self._srv:
                        self._accept()
                    elif s == self._r:
                        os.read(self._r, 4096)
                    else:
                        self._receive(s)
                self._maybe_advance()
        except (OSError, ValueError):
            if not self._stop.is_set():
                raise

    def _select_s(self) -> float:
        """Look again soon while waiting on someone (it may be stopped) or someone is frozen."""
        busy = self._waiting_since is not None or any(a.frozen for a in self._agents.values())
        return 0.05 if busy else 0.5

    def _accept(self) -> None:
        conn, _ = self._srv.accept()
        with self._lock:
            # It hears the present tick in its hello: nothing older is owed to it.
            self._agents[conn.fileno()] = _Agent(conn, acked=self.ticks, pid=_peer_pid(conn))
            conn.sendall(pack(MSG_HELLO, self.ticks, self.t))

    def _receive(self, s: socket.socket) -> None:
        agent = self._agents.get(s.fileno())
        try:
            kind, tick, deadline, links = unpack(recv_exact(s, MSG_SIZE))
        except (OSError, ConnectionError):
            self._drop(s)
            return
        if agent is None:
            return
        with self._lock:
            if kind == MSG_ACK:
                agent.acked = tick
            if tick != self.ticks:
                return                       # written before the agent heard the last advance
            if kind == MSG_ACK:
                self._emit_if_acked()
            elif kind == MSG_IDLE:
                agent.idle, agent.deadline, agent.links = True, deadline, links
            elif kind == MSG_BUSY:
                agent.idle = False

    def _drop(self, s: socket.socket) -> None:
        with self._lock:
            gone = self._agents.pop(s.fileno(), None)
            if gone is not None:
                self._orphans |= (set(gone.links) - self._read_links()) | (set(gone.links) & PEER_LINKS)
            self._emit_if_acked()
        try:
            s.close()
        except OSError:
            pass

    def _live(self) -> list:
        return [a for a in self._agents.values() if not a.frozen]

    def _read_links(self) -> set:
        return {link for a in self._live() for link in a.links}

    def _balanced(self) -> bool:
        host: dict[str, list] = {}
        for a in self._live():
            for link, (tx, rx, closed, _) in a.links.items():
                h = host.setdefault(link, [0, 0, False])
                h[0], h[1], h[2] = h[0] + tx, h[1] + rx, h[2] or closed
        # A link whose only reader is gone (or frozen) carries bytes nobody will read; a link
        # between two processes one of which is gone or frozen, too.
        away = {link for a in self._agents.values() if a.frozen for link in a.links} | self._orphans
        for link in PEER_LINKS & set(host):
            if link not in away:
                h_tx, h_rx, closed = host[link]
                if not closed and h_tx != h_rx:
                    return False             # closed: what is left on it is never read
        for link in (set(host) | set(self._sim)) - (away - set(host)) - PEER_LINKS:
            h_tx, h_rx, closed = host.get(link, (0, 0, False))
            s_tx, s_rx, pending = self._sim.get(link, (0, 0, 0))
            if h_tx != s_rx:
                return False                 # a command the simulator has not acted on yet
            if not closed and (h_rx != s_tx or pending):
                return False                 # bytes the host has not read yet
        return True

    def _emit_if_acked(self) -> None:
        if self._emit_pending and all(a.acked == self.ticks for a in self._live()):
            self._emit_pending = False
            t = self.t_released = self.t
            self._lock.release()
            # Outside the hub's lock: a simulator producing output counts its bytes through
            # note_sim_io, which takes it. No agent message is handled meanwhile (this thread is
            # the only one that reads them).
            try:
                for fn in self._on_advance:
                    fn(t)
            finally:
                self._lock.acquire()
            # What each link carries once t is produced, the bytes still waiting for room in
            # the line included: a process reads all of it at t.
            msg = self._written_msg()
            for a in self._live():
                try:
                    a.sock.sendall(msg)
                except OSError:
                    pass

    def _written_msg(self) -> bytes:
        return pack(MSG_WRITTEN, self.ticks, self.t_released,
                    {k: (c[0] + c[2], 0, False) for k, c in self._sim.items()})

    def _time_msg(self) -> bytes:
        # With the time, each link's foreseen next byte: a process wakes a silence watch only
        # if none is due by then (what on_advance(t) is about to write).
        return pack(MSG_TIME, self.ticks, self.t,
                    {k: (0, 0, False, v) for k, v in self._next_byte.items()})

    def _look_for_frozen(self, waited_on: list) -> None:
        """The processes the hub waits on that are stopped are frozen; the frozen that run
        again are told the present time (and what the simulators wrote for it) and count
        again from their acknowledgement."""
        now = time.monotonic()
        if waited_on:
            self._waiting_since = self._waiting_since or now
        else:
            self._waiting_since = None
        if self._waiting_since is not None and now - self._waiting_since >= FREEZE_LOOK_WALL_S:
            for a in waited_on:
                if _stopped(a.pid):
                    a.frozen, a.idle = True, False
            self._waiting_since = None
        for a in self._agents.values():
            if a.frozen and not _stopped(a.pid):
                a.frozen, a.idle = False, False
                try:
                    a.sock.sendall(self._time_msg())
                    if not self._emit_pending:
                        a.sock.sendall(self._written_msg())
                except OSError:
                    pass

    def _maybe_advance(self) -> None:
        with self._lock:
            if self._emit_pending:
                self._look_for_frozen([a for a in self._live() if a.acked != self.ticks])
                self._emit_if_acked()
                return
            agents = self._live()
            busy = [a for a in agents if not a.idle]
            balanced = not busy and self._balanced()
            # Waiting on a process that works, or on bytes one has not read: it may be stopped.
            self._look_for_frozen(busy or ([] if balanced else agents))
            if any(a.frozen for a in agents):
                return                       # looked at again at once, without them
            if not agents or busy:
                self._unbalanced_since = None
                return
            if not balanced:
                now = time.monotonic()
                self._unbalanced_since = self._unbalanced_since or now
                if now - self._unbalanced_since < STALL_WALL_S:
                    return
                self.stalls += 1
            self._unbalanced_since = None
            inf = float("inf")
            # A silence watch counts only if no byte is foreseen on its link by then.
            watches = [w for a in agents for link, (_, _, _, w) in a.links.items()
                       if w < inf and self._next_byte.get(link, inf) > w]
            target = min(min(a.deadline for a in agents),
                         min(self._events.values(), default=inf), min(watches, default=inf))
            if target == float("inf"):
                return                       # everyone waits for an event nobody will cause
            self.t = max(self.t, target)
            self.ticks += 1
            self._emit_pending = True
            for a in agents:
                a.idle = False
            msg = self._time_msg()
            for a in agents:
                try:
                    a.sock.sendall(msg)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._poke()
        self._thread.join(timeout=2.0)
        for a in list(self._agents.values()):
            try:
                a.sock.close()
            except OSError:
                pass
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._srv.close()
        try:
            os.unlink(self.address)
            os.rmdir(self._dir)
        except OSError:
            pass
