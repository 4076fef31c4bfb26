"""How a run ended: the one vocabulary the engine writes, the session stores and `info` shows."""
from __future__ import annotations

from enum import Enum


class EndStatus(str, Enum):
    RUNNING = "running"            # written at creation; a live writer
    COMPLETED = "completed"        # every step ran
    INTERRUPTED = "interrupted"    # the operator or a signal ended it (Ctrl-C, SIGTERM, SIGHUP, ...)
    ABORTED = "aborted"            # labkit ended it on purpose: a failed check, a fault, a lost link,
                                   # a full disk
    FAILED = "failed"              # an unexpected error ended it; the traceback is stored
    UNCLOSED = "unclosed"          # the reader's word for a file whose writer never closed it

    def __str__(self) -> str:
        return self.value


END_STATUSES = (EndStatus.COMPLETED, EndStatus.INTERRUPTED, EndStatus.ABORTED, EndStatus.FAILED)

# Exit status of `labkit run` (documented in docs/reliability.md).
EXIT_OK = 0                 # completed, table safe
EXIT_NOT_COMPLETED = 1      # interrupted, aborted or failed; table safe
EXIT_USAGE = 2              # a user mistake (bad file, bad option); nothing moved
EXIT_TABLE_UNSAFE = 3       # the safe stop was refused or its read-back shows an axis not off and open
EXIT_CALIBRATION_FAILED = 4  # the record is whole (table safe) but its calibration failed or was
                             # not stored (labkit.core.errors.CalibrationError); `labkit calibrate`
                             # too, for a session it read but could not calibrate
EXIT_SIGNAL = 130           # the CLI itself was interrupted outside a run

