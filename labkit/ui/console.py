"""Consoles that cannot break a run.

Every line a run prints goes through a `GuardedStream`: the first write or flush that fails (a
broken pipe when `tee` or `head` is gone, a terminal that closed, a full disk under a redirected
stdout) is caught there, once, and nothing more is written to that stream. What it could not
show goes to the session's event log instead (`Spill`), as `console: ...` events. rich's own
reaction to a broken pipe (SystemExit, and /dev/null over stdout) never happens: rich never sees
the error.
"""
from __future__ import annotations

import collections
import threading

from rich.console import Console

SPILL_MAX = 2000          # lines kept for the event log while no session is open to take them


def plain_console(stream) -> Console:
    # Never wraps: a log line is one line whatever the terminal width; never markup.
    return Console(file=stream, highlight=False, soft_wrap=True, emoji=False)


class GuardedStream:
    """A text stream whose write and flush never raise; `lost` says why it stopped."""

    def __init__(self, stream, name: str, on_lost=None):
        self._stream, self.name, self._on_lost = stream, name, on_lost
        self.lost: str | None = None

    def _fail(self, e: Exception) -> None:
        if self.lost is not None:
            return
        self.lost = (e.strerror or str(e)) if isinstance(e, OSError) else \
            ("closed" if isinstance(e, ValueError) else f"{type(e).__name__}: {e}")
        if self._on_lost is not None:
            self._on_lost(self)

    def write(self, text: str) -> int:
        if self.lost is None:
            try:
                self._stream.write(text)
            except Exception as e:  # noqa: BLE001 - any failure: the stream is gone for the run
                self._fail(e)
        return len(text)

    def flush(self) -> None:
        if self.lost is None:
            try:
                self._stream.flush()
            except Exception as e:  # noqa: BLE001
                self._fail(e)

    def isatty(self) -> bool:
        try:
            return bool(self._stream.isatty())
        except Exception:  # noqa: BLE001 - a closed stream is no terminal
            return False

    def fileno(self) -> int:
        return self._stream.fileno()

    @property
    def encoding(self) -> str:
        return getattr(self._stream, "encoding", None) or "utf-8"

    def __getattr__(self, name):
        return getattr(self._stream, name)


class Spill:
    """Console lines for the session's event log: written as they come while a session is open
    to take them, kept while none is (before it exists, after it closed), and `take`n at the
    end for the closed file."""

    def __init__(self):
        self._kept: collections.deque = collections.deque(maxlen=SPILL_MAX)
        self._sink = None
        self._lock = threading.Lock()

    def open_to(self, sink) -> None:
        """sink(t_s, level, message), e.g. a SessionWriter's add_event; what was kept goes first."""
        with self._lock:
            self._sink = sink
            self._write()

    def add(self, t_s: float, level: str, text: str) -> None:
        with self._lock:
            self._kept.append((t_s, level, f"console: {text}"))
            self._write()

    def _write(self) -> None:
        while self._sink is not None and self._kept:
            row = self._kept[0]
            try:
                self._sink(*row)
            except Exception:  # noqa: BLE001 - closed (or failing): kept for the closed file
                self._sink = None
                return
            self._kept.popleft()

    def take(self) -> list:
        with self._lock:
            rows, self._kept = list(self._kept), collections.deque(maxlen=SPILL_MAX)
            return rows
