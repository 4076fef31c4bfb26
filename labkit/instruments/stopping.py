"""A stop that does not give up: the safe-stop sequence (and its read-back) tried again, with a
growing pause, until the read-back confirms every axis off and open, however long the link is
down or the controller refuses. The run tries for a while, then hands the table to its guardian,
which tries for as long as it takes."""
from __future__ import annotations

from dataclasses import replace

from labkit.instruments.protocols import SafeStopReport

BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 4.0, 5.0)     # pause after the 1st, 2nd, ... failed attempt


def stop_until_confirmed(table, lines, clock, *, patience_s: float | None = None,
                         on_attempt=None, first: SafeStopReport | None = None,
                         cancel=None) -> SafeStopReport:
    """The safe stop until confirmed, or until `patience_s` of clock time have passed (None:
    for ever). `first`: an attempt already made. on_attempt(report, total_attempts, elapsed_s)
    after each failed one. The report's `attempts` counts every attempt of the sequence."""
    t0 = clock.now()
    total = 0
    report = first
    if report is not None:
        total = report.attempts
    k = 0
    while True:
        if report is not None:
            if report.confirmed:
                return replace(report, attempts=total)
            elapsed = clock.now() - t0
            if on_attempt is not None:
                on_attempt(replace(report, attempts=total), total, elapsed)
            if patience_s is not None and elapsed >= patience_s:
                return replace(report, attempts=total)
            clock.wait(cancel, BACKOFF_S[min(k, len(BACKOFF_S) - 1)])
            k += 1
        report = table.safe_stop(lines)
        total += report.attempts
