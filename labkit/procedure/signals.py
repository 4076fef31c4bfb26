"""The run's signal handlers: SIGINT, SIGTERM, SIGHUP and SIGQUIT become stop requests, and
before the engine exists a remembered refusal of the start."""
from __future__ import annotations

import signal
import threading

from labkit.core.errors import LabkitError

SIGNAL_REASONS = {
    signal.SIGINT: "operator interrupt (Ctrl-C)",
    signal.SIGTERM: "SIGTERM: asked to terminate",
    signal.SIGHUP: "SIGHUP: the controlling terminal closed or the login session hung up",
    signal.SIGQUIT: "SIGQUIT: asked to quit",
}


class SignalGuard:
    """SIGINT, SIGTERM, SIGHUP and SIGQUIT become stop requests (never an exception in the
    middle of a command); before the engine exists they are remembered and refuse the start."""

    def __init__(self, ui=None):
        self.engine = None
        self.pending: tuple[str, int] | None = None
        self._old: dict = {}
        self._counts: dict = {}
        self.ui = ui

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNAL_REASONS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def _handle(self, signum, frame):
        n = self._counts[signum] = self._counts.get(signum, 0) + 1
        reason = SIGNAL_REASONS.get(signum, f"signal {signum}")
        if n > 1 and signum == signal.SIGINT:
            reason += " twice: straight to the safe state"
        if self.engine is not None:
            self.engine.request_stop(reason, immediate=n > 1 or signum != signal.SIGINT)
        else:
            self.pending = (reason, n)
        ui = self.ui
        if ui is not None:
            ui.signal(reason, first=n == 1, running=self.engine is not None)

    def check(self) -> None:
        if self.pending is not None and self.engine is None:
            raise RunRefused(f"{self.pending[0]} before the run started; nothing was moved")


class RunRefused(LabkitError):
    """The run ended before it owned the table: nothing was sent to it."""


