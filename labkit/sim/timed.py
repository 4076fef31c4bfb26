"""Things a simulator does at instants of its own clock, nobody asking: a fault, a restart, a
link that goes down and comes back. In virtual time the lockstep hub stops at each instant and
runs the action before any process hears of that time (so a command sent at it already meets
its effect); on a scaled wall clock a thread waits for it."""
from __future__ import annotations

import threading


class TimedActions:
    def __init__(self, clock, hub=None, name: str = "timed"):
        self.clock, self.hub, self.name = clock, hub, name
        self._due: list[tuple[float, int, object]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if hub is not None:
            hub.on_advance(self._run_due)

    def at(self, t_s: float, fn) -> None:
        """fn(t_s) once the clock reaches t_s (never before)."""
        with self._lock:
            self._due.append((float(t_s), len(self._due), fn))
            self._due.sort(key=lambda x: (x[0], x[1]))
        self._declare()

    def start(self) -> None:
        if self.hub is None and self._due and self._thread is None:
            self._thread = threading.Thread(target=self._wall_loop, name=f"{self.name}-actions",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self.hub is not None:
            self.hub.set_event(self.name, None)
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _declare(self) -> None:
        if self.hub is not None:
            with self._lock:
                nxt = self._due[0][0] if self._due and not self._stop.is_set() else None
            self.hub.set_event(self.name, nxt)

    def _run_due(self, t_s: float) -> None:
        while True:
            with self._lock:
                if not self._due or self._due[0][0] > t_s or self._stop.is_set():
                    break
                t_due, _, fn = self._due.pop(0)
            fn(t_due)
        self._declare()

    def _wall_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                nxt = self._due[0][0] if self._due else None
            if nxt is None:
                return
            left = nxt - self.clock.now()
            if left > 0:
                self._stop.wait(min(left / (self.clock.speed or 1.0), 0.05))
                continue
            self._run_due(self.clock.now())
