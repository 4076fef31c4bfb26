"""The line between a run and its guardian: a Unix socket pair that only the two hold, carrying
one JSON object per line each way, and file descriptors (the instrument locks) with them.

Run -> guardian: config (first), open, lock (with a descriptor), session, watch, step, hb
(heartbeat, with the run's telemetry reads since the last), stopping, takeover, bye.
Guardian -> run: ready, hb, trip, stopped, taken.
A side that reads end-of-file knows the other is gone.
"""
from __future__ import annotations

import json
import os
import select
import socket
import threading
import time

MAX_FDS = 8
LINK = "guard"                 # its name on the lockstep clock (labkit.core.clock.PEER_LINKS)
HEARTBEAT_TIMEOUT_S = 1.0      # a side silent this long (clock time) is gone
SETTLE_WALL_S = 0.1            # ... once its words, if any, have had this long to be read


class Wire:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self._buf = b""
        self._fds: list[int] = []
        self._send_lock = threading.Lock()
        self.closed = False
        # Once both ends count (`count_on`), every byte each way is told to the clock: in virtual
        # time nothing happens while a message is on its way, so a heartbeat is heard at the
        # instant it was sent, whatever the machine's load. A message's bytes count as read
        # only when the next one is asked for: until then the reader is still acting on it
        # (a heartbeat heard is a heartbeat taken into account before time goes on).
        self._clock = None
        self._owed_rx = 0
        self.taken = 0                 # messages taken so far

    def count_on(self, clock) -> None:
        """Count from now on (None: no more). Bytes already read past the last message taken
        were written after the other end began counting: they count as their messages are
        taken."""
        self._clock = clock
        self._owed_rx = 0

    def _note(self, tx: int = 0, rx: int = 0) -> None:
        if self._clock is not None:
            self._clock.note_io(LINK, tx=tx, rx=rx)

    def send(self, msg: dict, fds: tuple[int, ...] = (), block: bool = True) -> bool:
        """False when the other side is gone (or, not blocking, when its line is full)."""
        data = (json.dumps(msg, separators=(",", ":")) + "\n").encode("utf-8")
        with self._send_lock:
            try:
                if fds:
                    sent = socket.send_fds(self.sock, [data], list(fds))
                elif block:
                    self.sock.sendall(data)
                    sent = len(data)
                else:
                    sent = self.sock.send(data, socket.MSG_DONTWAIT)
                    if sent < len(data):          # a full line: the rest, waiting for room
                        self.sock.sendall(data[sent:])
                        sent = len(data)
                self._note(tx=sent)
                return True
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                return False

    def recv(self) -> dict | None:
        """The next message (its descriptors in `take_fds()`); None: the other side is gone."""
        if self._owed_rx:
            self._note(rx=self._owed_rx)          # the last message has been acted on
            self._owed_rx = 0
        while b"\n" not in self._buf:
            try:
                data, fds, _, _ = socket.recv_fds(self.sock, 65536, MAX_FDS)
            except InterruptedError:
                continue
            except OSError:
                data, fds = b"", []
            self._fds += fds
            if not data:
                self.closed = True
                return None
            self._buf += data
        line, _, self._buf = self._buf.partition(b"\n")
        self._owed_rx = len(line) + 1
        self.taken += 1
        try:
            return json.loads(line)
        except ValueError:
            return {"op": "garbled", "text": line[:200].decode("utf-8", "replace")}

    def pending(self) -> bool:
        """Whether the other side has said something not yet acted on: a message being
        handled, one buffered, or bytes (or its end) waiting on the socket. Silence is judged
        only without: a run that was itself frozen reads what its guardian said meanwhile
        before it calls the guardian silent."""
        if self._owed_rx or b"\n" in self._buf:
            return True
        try:
            ready, _, _ = select.select([self.sock], [], [], 0)
        except (OSError, ValueError):
            return False
        return bool(ready)

    def settled(self, wall_s: float = SETTLE_WALL_S) -> bool:
        """Silence, not a backlog: nothing pending and no message taken over `wall_s` of the
        host's time (a reader just woken from a freeze may hold bytes it has not yet put in
        its buffer). In virtual time the clock waits meanwhile: the asker is busy."""
        n, end = self.taken, time.monotonic() + wall_s
        while True:
            if self.pending() or self.taken != n:
                return False
            if time.monotonic() >= end:
                return True
            time.sleep(0.01)

    def take_fds(self) -> list[int]:
        fds, self._fds = self._fds, []
        return fds

    def close(self) -> None:
        """Shut the line first, so a thread reading it wakes with end-of-file; the clock is
        told the line is closed (what is left on it will never be read)."""
        self.closed = True
        if self._clock is not None:
            self._clock.note_io(LINK, closed=True)
        for end in (lambda: self.sock.shutdown(socket.SHUT_RDWR), self.sock.close):
            try:
                end()
            except OSError:
                pass


def pair() -> tuple[Wire, socket.socket]:
    """(the run's end, the guardian's end to pass to it)."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    os.set_inheritable(b.fileno(), True)
    return Wire(a), b
