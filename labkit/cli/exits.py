"""Exit status of every command: the one table each `--help` epilog and docs/cli.md show.

A command not listed in COMMANDS returns only the common ones. A new status goes into
core/status.py (its number) and here (what it means for each command that returns it)."""
from __future__ import annotations

import textwrap

from labkit.core.status import (EXIT_CALIBRATION_FAILED, EXIT_NOT_COMPLETED, EXIT_OK,
                                EXIT_SIGNAL, EXIT_TABLE_UNSAFE, EXIT_USAGE)

USAGE = (EXIT_USAGE, "a mistake in the command line or in a file it names (the error line "
                     "says which); nothing was changed")
SIGNAL = (EXIT_SIGNAL, "interrupted (Ctrl-C) before it finished")
COMMON = ((EXIT_OK, "done"), USAGE, SIGNAL)
UNSAFE = "the table is not confirmed safe: check it before anyone approaches it"

# command words (as typed after `labkit`) -> (status, what it means), in the order printed
COMMANDS: dict[str, tuple[tuple[int, str], ...]] = {
    "run": ((EXIT_OK, "completed; the table safe (read back)"),
            (EXIT_NOT_COMPLETED, "interrupted, aborted or failed; the table safe (read back)"),
            (EXIT_USAGE, "a mistake in the command line, the procedure or the station (the "
                         "error line says which); nothing moved"),
            (EXIT_TABLE_UNSAFE, UNSAFE),
            (EXIT_CALIBRATION_FAILED, "completed and the table safe, but the end-of-run "
                                      "calibration failed (the session is kept: `labkit "
                                      "calibrate SESSION` tries again)"),
            (EXIT_SIGNAL, "interrupted (Ctrl-C) before the run began; nothing moved")),
    "calibrate": ((EXIT_OK, "every session calibrated"),
                  (EXIT_NOT_COMPLETED, "a session met an unexpected error (its traceback "
                                       "follows its error line)"),
                  (EXIT_USAGE, "a session could not be read (its error line says why), or a "
                               "mistake in the command line"),
                  (EXIT_CALIBRATION_FAILED, "every session was read, and a calibration failed "
                                            "or could not be stored (its error line says why; "
                                            "the session is as it was)"),
                  SIGNAL),
    "report": ((EXIT_OK, "the report is written and every session calibrated"),
               (EXIT_USAGE, "a session could not be calibrated (the report is written without "
                            "it, and its error line says why), or a mistake in the command line"),
               SIGNAL),
    "info": ((EXIT_OK, "every session summarised"),
             (EXIT_USAGE, "a file is not a readable session (its error line says why), or a "
                          "mistake in the command line"),
             SIGNAL),
    "station check": ((EXIT_OK, "every instrument identified"),
                      (EXIT_NOT_COMPLETED, "an instrument was not identified, or is not the "
                                           "station's"),
                      USAGE,
                      (EXIT_TABLE_UNSAFE, "the table is live (an axis closed or turning) and no "
                                          "labkit process owns it: `labkit stop` brings it to "
                                          "the safe state"),
                      SIGNAL),
    "stop": ((EXIT_OK, "the table is safe (read back)"),
             (EXIT_USAGE, "the table could not be reached, or a mistake in the command line"),
             (EXIT_TABLE_UNSAFE, "the stop was not confirmed (or given up by hand): check the "
                                 "table before anyone approaches it"),
             SIGNAL),
    "sim": ((EXIT_OK, "stopped by Ctrl-C"), USAGE),
    "watch": ((EXIT_OK, "stopped (Ctrl-C, or the end of --linger)"), USAGE),
}


def codes(command: str) -> tuple[tuple[int, str], ...]:
    return COMMANDS.get(command, COMMON)


def epilog(command: str) -> str:
    """The `exit status:` block of `labkit <command> --help`."""
    rows = codes(command)
    width = max(len(str(c)) for c, _ in rows)
    return "exit status:\n" + "\n".join(
        textwrap.fill(what, 79, initial_indent=f"  {c:<{width}}  ",
                      subsequent_indent=" " * (width + 4)) for c, what in rows)
