"""Clocks. Everything in labkit that waits, waits through a clock, so one code path serves the
bench (wall time), a rehearsal at a chosen speed (scaled wall time) and the simulated lab in
virtual time, where the world owns the only clock and time advances in lockstep with the traffic.

The contract every clock keeps:
- `now()`: seconds since the clock's epoch (simulated seconds on the simulators);
- `participant(name)`: a handle for a thread that acts on instruments; it is *busy* from creation
  until it waits, and the clock never moves past a time at which some participant is busy;
- `wait(wake, timeout_s)`: idle until `wake` is set or `timeout_s` of clock time has passed;
- `waiting(deadline_s, link=)`: idle while blocked in I/O that only the passing of time can
  answer (a serial read); the clock may run on to the deadline, not past it. It yields a handle
  whose `silent` says, once the I/O returned nothing, that the deadline has passed with the link
  quiet. With `link` named, in virtual time the deadline is a silence watch: it costs no
  lockstep round while the link's simulator has bytes due before it;
- `note_io(link, tx=, rx=)`: bytes written to / read from a simulated serial link, so virtual time
  does not advance while bytes are in flight. Wall clocks ignore it.
Wall clocks implement participants as no-ops: on the bench nothing waits for anyone.
"""
from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from typing import Iterator, Protocol


# Periodic work (the engine's looks, table telemetry) falls at k * period + GRID_OFFSET_S of clock
# time: the instants of different periods that are multiples of one another coincide (in
# virtual time one lockstep round serves them all), and none is a whole second or tenth, where
# plans' steps start and end (two threads acting at one virtual instant are ordered by the
# machine, not by the plan).
GRID_OFFSET_S = 0.05


def next_on_grid(now_s: float, period_s: float) -> float:
    """The first instant k * period_s + GRID_OFFSET_S (k whole) after now_s."""
    k = math.floor((now_s - GRID_OFFSET_S) / period_s + 1e-9) + 1
    return k * period_s + GRID_OFFSET_S


class Clock(Protocol):
    virtual: bool

    @property
    def speed(self) -> float | None: ...   # None: as fast as the traffic allows (virtual time)

    def now(self) -> float: ...
    def participant(self, name: str) -> "Participant": ...
    def wait(self, wake: threading.Event | None, timeout_s: float) -> bool: ...
    def sleep(self, dt_s: float) -> None: ...
    def waiting(self, deadline_s: float | None, wake: threading.Event | None = None,
                link: str | None = None): ...
    def note_io(self, link: str, tx: int = 0, rx: int = 0, closed: bool = False) -> None: ...


class Participant(Protocol):
    name: str

    def bind(self) -> None: ...
    def close(self) -> None: ...


# ---------------------------------------------------------------------------- wall clocks

class DeadlineWait:
    """A blocking wait on a clock that moves by itself: silent once its deadline has passed."""

    def __init__(self, clock, deadline_s: float | None):
        self._clock, self._deadline_s = clock, deadline_s

    @property
    def silent(self) -> bool:
        return self._deadline_s is not None and self._clock.now() >= self._deadline_s


class _NoParticipant:
    def __init__(self, name: str):
        self.name = name

    def bind(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class WallClock:
    """Clock time = speed x (host monotonic time - t0). Two processes that share (t0, speed)
    agree on the time without talking to each other."""

    virtual = False

    def __init__(self, speed: float = 1.0, t0_mono_s: float | None = None):
        if not speed > 0:
            raise ValueError(f"clock speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self.t0_mono_s = time.monotonic() if t0_mono_s is None else float(t0_mono_s)

    def now(self) -> float:
        return (time.monotonic() - self.t0_mono_s) * self.speed

    def from_monotonic(self, t_mono_s: float) -> float:
        return (t_mono_s - self.t0_mono_s) * self.speed

    def participant(self, name: str) -> _NoParticipant:
        return _NoParticipant(name)

    def wait(self, wake: threading.Event | None, timeout_s: float) -> bool:
        if wake is None:
            self.sleep(timeout_s)
            return False
        return wake.wait(max(timeout_s, 0.0) / self.speed)

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s / self.speed)

    @contextlib.contextmanager
    def waiting(self, deadline_s: float | None, wake: threading.Event | None = None,
                link: str | None = None) -> Iterator[DeadlineWait]:
        yield DeadlineWait(self, deadline_s)

    def note_io(self, link: str, tx: int = 0, rx: int = 0, closed: bool = False) -> None:
        pass


class RealClock(WallClock):
    """Wall time: the only clock of a run that touches a real instrument."""

    def __init__(self, t0_mono_s: float | None = None):
        super().__init__(1.0, t0_mono_s)


SimClock = WallClock      # a scaled wall clock: simulators at a chosen speed


# ---------------------------------------------------------------------------- virtual time

# One message per state change, fixed size: kind, tick, time or deadline (inf: none), then up to
# MAX_LINKS (link id, tx, rx, closed, instant) records. The instant is, from a process, its
# earliest silence watch on the link (inf: none); from the hub, the instant of the link's next
# byte as its simulator foresees it (inf: none foreseen).
MAX_LINKS = 4
_HEAD = struct.Struct("<BIdB")
_LINK = struct.Struct("<BQQBd")
MSG_IDLE, MSG_BUSY, MSG_TIME, MSG_HELLO, MSG_ACK, MSG_WRITTEN = 1, 2, 3, 4, 5, 6
LINK_IDS = {"imu": 1, "gps": 2, "aux": 3, "guard": 4}
# Links between two processes of labkit (no simulator at either end): a run and its guardian.
# Nothing is in flight when the bytes written on it, by every process, equal the bytes read.
PEER_LINKS = frozenset({"guard"})
MSG_SIZE = _HEAD.size + MAX_LINKS * _LINK.size


def pack(kind: int, seq: int, t_s: float, links: dict | None = None) -> bytes:
    links = links or {}
    out = [_HEAD.pack(kind, seq, t_s, len(links))]
    for name, (tx, rx, closed, *instant) in list(links.items())[:MAX_LINKS]:
        out.append(_LINK.pack(LINK_IDS[name], tx, rx, int(closed),
                              instant[0] if instant else float("inf")))
    body = b"".join(out)
    return body + bytes(MSG_SIZE - len(body))


def unpack(msg: bytes) -> tuple[int, int, float, dict]:
    kind, seq, t_s, n = _HEAD.unpack_from(msg)
    names = {v: k for k, v in LINK_IDS.items()}
    links = {}
    for i in range(n):
        lid, tx, rx, closed, instant = _LINK.unpack_from(msg, _HEAD.size + i * _LINK.size)
        links[names[lid]] = (tx, rx, bool(closed), instant)
    return kind, seq, t_s, links


def recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("lockstep peer closed the connection")
        buf += chunk
    return bytes(buf)


_BUSY, _WAITING = 0, 1


class _Part:
    """One acting thread of a lockstep process."""

    def __init__(self, clock: "LockstepClock", name: str):
        self.clock, self.name = clock, name
        self.state = _BUSY
        self.deadline = float("inf")
        self.wake: threading.Event | None = None
        self.link: str | None = None     # a silence watch on this link (see waiting)
        self.silent = False              # its last wait ended at the deadline, the link quiet
        self.closed = False
        # Its own condition on the clock's lock: a new time wakes only the threads it is due for.
        self.cv = threading.Condition(clock._lock)

    def bind(self) -> None:
        self.clock._local.part = self

    def close(self) -> None:
        self.clock._remove(self)

    def __enter__(self):
        self.bind()
        return self

    def __exit__(self, *exc):
        self.close()


class LockstepWake(threading.Event):
    """An event that, when set, makes the participant waiting on it busy at once: virtual time
    stops for it (set from any thread or a signal handler)."""

    def __init__(self, clock: "LockstepClock"):
        super().__init__()
        self._clock = clock

    def set(self) -> None:
        super().set()
        self._clock._woken(self)


class LockstepClock:
    """A process's agent of the virtual clock served by the simulators (labkit.sim.lockstep).

    The agent tells the hub when every participant of this process is idle (and until when) and
    how many bytes it has sent and read on each simulated serial link; the hub advances time when
    every process is idle and no byte is in flight, and says so. Waits never poll virtual time:
    a participant blocks until the hub's new time reaches its deadline or its wake is set.
    """

    virtual = True
    lockstep = True          # time passes only while every participant waits (drivers ask)
    speed = None
    # A wait in a signal-handling thread wakes this often (wall seconds) to let handlers run.
    _WALL_TICK_S = 0.05

    def __init__(self, address: str):
        self.address = address
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.connect(address)
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._t = 0.0
        self._tick = 0          # the hub's latest tick this agent has acted on
        self._parts: list[_Part] = []
        self._io: dict[str, list] = {}
        # What the simulators had written on each link once they produced the latest time
        # (MSG_WRITTEN), and the tick it is for.
        self._sim_tx: dict[str, int] = {}
        self._written_tick = -1
        self._reported: tuple | None = None
        self._dead: Exception | None = None
        self._local = threading.local()
        kind, tick, t, _ = unpack(recv_exact(self._sock, MSG_SIZE))
        if kind != MSG_HELLO:
            raise ConnectionError(f"{address}: not a lockstep clock (message kind {kind})")
        self._t, self._tick = t, tick
        self._written_tick = tick        # nothing written that this process could wait for
        self.participant("main").bind()
        self._rx = threading.Thread(target=self._receive, name="lockstep-agent", daemon=True)
        self._rx.start()

    # -- clock --------------------------------------------------------------------------------
    def now(self) -> float:
        return self._t

    def participant(self, name: str) -> _Part:
        with self._lock:
            p = _Part(self, name)
            self._parts.append(p)
            self._report()
            return p

    def _current(self) -> _Part:
        p = getattr(self._local, "part", None)
        if p is None or p.closed:
            # A thread the clock does not know acts on a simulated instrument: time could run
            # past it. Make it a participant now (late is better than never) and say so once.
            p = self.participant(threading.current_thread().name)
            p.bind()
        return p

    def wake(self) -> LockstepWake:
        return LockstepWake(self)

    def wait(self, wake: threading.Event | None, timeout_s: float) -> bool:
        p = self._current()
        with self._cv:
            if wake is not None and wake.is_set():
                return True
            p.deadline = self._t + max(float(timeout_s), 0.0)
            p.wake = wake
            p.state = _WAITING
            self._report()
            while p.state == _WAITING and self._dead is None:
                if wake is not None and wake.is_set():   # a plain Event (not LockstepWake)
                    p.state = _BUSY
                    break
                p.cv.wait(self._WALL_TICK_S)
            p.state, p.wake, p.deadline = _BUSY, None, float("inf")
            if self._dead is not None:
                raise self._dead
            return bool(wake is not None and wake.is_set())

    def sleep(self, dt_s: float) -> None:
        self.wait(None, dt_s)

    @contextlib.contextmanager
    def waiting(self, deadline_s: float | None, wake: threading.Event | None = None,
                link: str | None = None) -> Iterator[_Part]:
        """Blocking I/O inside counts as waiting until deadline_s; setting `wake` (made by
        wake()) makes the participant busy at once, before it even leaves the blocking call.

        With `link`, the deadline watches the link for silence: the hub stops there only if
        the link's simulator foresees no byte by then, and wakes the participant at it only
        then (`silent` set). Bytes due instead wake it by their arrival, so a read cut short
        by its wall timeout just before they came is not taken for silence."""
        p = self._current()
        with self._lock:
            p.silent = False
            past = deadline_s is not None and deadline_s <= self._t
            if (past and link is None) or (wake is not None and wake.is_set()):
                p.silent = past
                yield p
                return
            p.deadline = float("inf") if deadline_s is None else float(deadline_s)
            p.wake = wake
            p.link = link if deadline_s is not None else None
            if p.link is not None:
                self._io.setdefault(p.link, [0, 0, False])
            p.state = _WAITING
            self._report()
        try:
            yield p
        finally:
            with self._lock:
                # Leaving the wait without telling the hub is safe: bytes that arrived hold the
                # clock through the link counters, and time never passes the deadline given.
                p.state, p.deadline, p.wake, p.link = _BUSY, float("inf"), None, None

    def note_io(self, link: str, tx: int = 0, rx: int = 0, closed: bool = False) -> None:
        with self._lock:
            c = self._io.setdefault(link, [0, 0, False])
            c[0] += tx
            c[1] += rx
            c[2] = c[2] or closed
            self._report()

    def unread(self, link: str, just_read: int) -> int:
        """Bytes the simulators wrote on `link` for the current instant that this process has
        not read yet, having just read `just_read` more than it has counted. A read that
        returns part of an instant's bytes (a pty hands them over in pieces, at the machine's
        pace) reads the rest before anything is stamped: what one instant delivers is one
        read, whatever the load."""
        with self._cv:
            while self._written_tick < self._tick and self._dead is None:
                self._cv.wait(self._WALL_TICK_S)
            have = self._io.get(link, [0, 0, False])[1] + just_read
            return max(0, self._sim_tx.get(link, have) - have)

    # -- agent --------------------------------------------------------------------------------
    def _remove(self, p: _Part) -> None:
        with self._lock:
            if not p.closed:
                p.closed = True
                self._parts = [q for q in self._parts if q is not p]
                self._report()

    def _woken(self, wake: threading.Event) -> None:
        with self._cv:
            woken = [p for p in self._parts if p.state == _WAITING and p.wake is wake]
            for p in woken:
                p.state = _BUSY
            self._report()
            for p in woken:
                p.cv.notify()

    def _report(self) -> None:
        """Send IDLE (with the earliest deadline and the link counters) when every participant
        waits, BUSY when one stopped waiting without the hub's say; only on a change."""
        if self._dead is not None:
            return
        idle = all(p.state == _WAITING for p in self._parts)
        if not idle and self._reported is not None and self._reported[0] is False:
            return                           # busy, and already said so
        inf = float("inf")
        deadline = min((p.deadline for p in self._parts if p.link is None), default=inf)
        watch: dict[str, float] = {}
        for p in self._parts:
            if p.link is not None:
                watch[p.link] = min(watch.get(p.link, inf), p.deadline)
        links = {k: (v[0], v[1], v[2], watch.get(k, inf)) for k, v in self._io.items()}
        state = (idle, deadline if idle else None, tuple(sorted(links.items())) if idle else None)
        if state == self._reported:
            return
        self._reported = state
        # The tick acknowledges the latest time heard: the hub ignores an idle report written
        # before this process learnt of the last advance.
        msg = pack(MSG_IDLE if idle else MSG_BUSY, self._tick, deadline, links if idle else None)
        try:
            self._sock.sendall(msg)
        except OSError as e:
            self._dead = ConnectionError(f"lockstep clock {self.address}: {e}")
            self._notify_everyone()

    def _receive(self) -> None:
        inf = float("inf")
        try:
            while True:
                kind, tick, t, next_byte = unpack(recv_exact(self._sock, MSG_SIZE))
                if kind == MSG_WRITTEN:
                    with self._cv:
                        self._sim_tx.update({k: v[0] for k, v in next_byte.items()})
                        self._written_tick = tick
                        self._cv.notify_all()
                    continue
                if kind != MSG_TIME:
                    continue
                with self._cv:
                    self._t, self._tick = t, tick
                    # A silence watch whose link has a byte due by t is not due: the byte
                    # wakes it (the hub never runs past a watch that could expire).
                    due = [p for p in self._parts if p.state == _WAITING and p.deadline <= t
                           and not (p.link is not None
                                    and next_byte.get(p.link, (0, 0, False, inf))[3] <= t)]
                    for p in due:
                        p.state = _BUSY
                        p.silent = True
                    # The hub lets the simulators produce what happened up to t only once every
                    # process knows it is t: a byte read now is stamped with the right time.
                    self._sock.sendall(pack(MSG_ACK, tick, t))
                    # The hub counts this process busy from the tick on: report only when idle
                    # again (even if nothing changed, the hub needs that fresh word).
                    self._reported = (False, None, None)
                    self._report()
                    for p in due:
                        p.cv.notify()
        except (OSError, ConnectionError) as e:
            with self._cv:
                self._dead = ConnectionError(f"lockstep clock {self.address}: the simulators' "
                                             f"clock went away ({e})")
                self._notify_everyone()

    def _notify_everyone(self) -> None:
        for p in self._parts:
            p.cv.notify_all()

    def close(self) -> None:
        """Leave the hub: it hears end-of-file at once (a shutdown wakes our own reader too,
        which a close from this thread would not)."""
        for op in (lambda: self._sock.shutdown(socket.SHUT_RDWR), self._sock.close):
            try:
                op()
            except OSError:
                pass


def wake_event(clock) -> threading.Event:
    """An event the given clock's waits notice at once."""
    maker = getattr(clock, "wake", None)
    return maker() if maker is not None else threading.Event()
