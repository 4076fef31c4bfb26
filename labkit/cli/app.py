"""The `labkit` command: its parser, assembled from the command modules, and the one place a
command's outcome becomes an exit status."""
from __future__ import annotations

import argparse
import os
import sys
import warnings

from labkit import __version__
from labkit.cli import calibrate, navigate, plan, registry, report, run, sessions, sim, station, watch
from labkit.cli.common import skip_teardown, teardown_skipped
from labkit.core.errors import LabkitError

# Each adds its command's parser, its arguments beside its handler; in the order `--help` lists them.
COMMANDS = (run.add_run, plan.add_check, plan.add_procedures, sim.add_sim, sessions.add_info,
            watch.add_watch, sessions.add_import, sessions.add_import_gps, calibrate.add_calibrate,
            report.add_report, report.add_history, registry.add_registry, station.add_station,
            station.add_stop, plan.add_schema, navigate.add_navigate, sessions.add_repair)


class _Parser(argparse.ArgumentParser):
    """A mistake on the command line is one line naming it, not the whole usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} ('{self.prog} --help' lists the options)\n")


def build_parser() -> argparse.ArgumentParser:
    from labkit.core.gpstime import leap_table_note

    p = _Parser(prog="labkit", description=(
        "IMU calibration on a three-axis rate table: run procedures, record sessions, "
        "calibrate, report."))
    p.add_argument("--version", action="version",
                   version=f"labkit {__version__}; {leap_table_note()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return p


def _plain_warning(message, category, filename, lineno, line=None) -> str:
    # A library's warning reaches the technician as a sentence, not as `module.py:109: ...`.
    return f"labkit: warning: {message}\n"


def main(argv=None) -> int:
    warnings.formatwarning = _plain_warning
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except LabkitError as e:
        print(f"labkit {args.command}: error: {e}", file=sys.stderr)
        if getattr(e, "hdf5_write_failed", False):
            skip_teardown()
        return getattr(e, "exit_code", 2)   # 3: refused, and a table found live stays unsafe
    except KeyboardInterrupt:
        print(f"labkit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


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
