"""The `labkit` command: its parser, assembled from the command modules, and the one place where
what a command raised becomes an error line `labkit <command>: error: ...` and an exit status."""
from __future__ import annotations

import argparse
import os
import sys
import warnings

from labkit import __version__
from labkit.cli import (calibrate, completion, navigate, plan, registry, report, run, sessions,
                        sim, station, watch)
from labkit.cli.common import (Epilog, HelpFormatter, global_options, prog_of, say_error,
                               skip_teardown, teardown_skipped)
from labkit.cli.console import log_to
from labkit.cli.exits import epilog
from labkit.core.errors import LabkitError
from labkit.core.status import EXIT_OK, EXIT_SIGNAL, EXIT_USAGE
from labkit.core.wording import os_error_text

# Each adds its command's parser, its arguments beside its handler; in the order `--help` lists them.
COMMANDS = (run.add_run, plan.add_check, plan.add_procedures, sim.add_sim, sessions.add_info,
            watch.add_watch, sessions.add_import, sessions.add_import_gps, calibrate.add_calibrate,
            report.add_report, report.add_history, registry.add_registry, station.add_station,
            station.add_stop, plan.add_schema, navigate.add_navigate, sessions.add_repair,
            completion.add_completion)


class _Parser(argparse.ArgumentParser):
    """A mistake on the command line is one line naming it, not the whole usage block."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} ('{self.prog} --help' lists the "
                              f"options)\n")


def build_parser() -> argparse.ArgumentParser:
    from labkit.core.gpstime import leap_table_note

    p = _Parser(prog="labkit", description=(
        "IMU calibration on a three-axis rate table: run procedures, record sessions, "
        "calibrate, report."), parents=[global_options(top=True)], formatter_class=HelpFormatter,
        epilog=Epilog(epilog("labkit") + "\n\n`labkit COMMAND --help` tells more; "
                      "docs/cli.md: the conventions every command follows."))
    p.add_argument("--version", action="version",
                   version=f"labkit {__version__}; {leap_table_note()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return p


def _plain_warning(message, category, filename, lineno, line=None) -> str:
    # A library's warning reaches the technician as a sentence, not as `module.py:109: ...`.
    return f"labkit: warning: {message}\n"


def main(argv=None) -> int:
    warnings.formatwarning = _plain_warning
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:               # said by the command they were given to, not by `labkit`
        getattr(args, "command_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command is None:
        parser.print_help()               # bare `labkit`: the commands
        return EXIT_OK
    prog = prog_of(args)
    try:
        with log_to(args.log_file, args.verbose, args.quiet, prog, argv):
            return _call(args, prog)
    except LabkitError as e:          # the log file itself cannot be written
        say_error(prog, str(e))
        return EXIT_USAGE


def _call(args, prog: str) -> int:
    try:
        return args.handler(args)
    except LabkitError as e:
        say_error(prog, str(e))
        if getattr(e, "hdf5_write_failed", False):
            skip_teardown()
        return getattr(e, "exit_code", EXIT_USAGE)  # 3: refused, and a table found live stays unsafe
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_SIGNAL
    except BrokenPipeError:
        return EXIT_OK
    except OSError as e:    # a file named by the user (an output folder, a file it names)
        said = os_error_text(e)
        if said is None:
            raise
        say_error(prog, said)
        return EXIT_USAGE


def entry() -> None:
    """The `labkit` command. After a run, and after a failed HDF5 write (a full disk: the
    library's state can then crash the interpreter's teardown), the table is safe, the session
    closed as far as it can be and the end printed, so the process leaves without that
    teardown."""
    rc = main()
    if teardown_skipped():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass                          # a closed pipe: nothing more can be said
        os._exit(rc)
    sys.exit(rc)
