"""What the commands share: how a command's parser is made (the options every command takes,
its exit status epilog), the registry options, the session inputs, the error and warning lines."""
from __future__ import annotations

import argparse
import sys

from labkit.cli import exits
from labkit.core.errors import LabkitError
from labkit.core.status import EXIT_CALIBRATION_FAILED
from labkit.core.wording import os_error_text, plain

# Leave without the interpreter's teardown: after a run has ended (nothing is left open), and
# after HDF5 failed mid-write (its teardown at exit can then crash).
_skip_teardown = False


def skip_teardown() -> None:
    global _skip_teardown
    _skip_teardown = True


def teardown_skipped() -> bool:
    return _skip_teardown


class Epilog(str):
    """Help text printed as it is written (the exit status table), not refilled."""


class HelpFormatter(argparse.HelpFormatter):
    def _fill_text(self, text, width, indent):
        if isinstance(text, Epilog):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def global_options(top: bool) -> argparse.ArgumentParser:
    """-v, -q and --log-file, before the command or after it. Below the top, an option not
    given leaves the value the top parser set (SUPPRESS), so `labkit -q run X` and
    `labkit run X -q` are the same."""
    p = argparse.ArgumentParser(add_help=False)
    unset = (lambda v: v) if top else (lambda v: argparse.SUPPRESS)
    g = p.add_argument_group("options of every command")
    g.add_argument("-v", "--verbose", action="count", default=unset(0),
                   help="more detail: labkit's log at info level on the error stream "
                   "(-vv: debug)")
    g.add_argument("-q", "--quiet", action="store_true", default=unset(False),
                   help="no progress and no log lines: results, warnings and errors only")
    g.add_argument("--log-file", metavar="FILE", default=unset(None),
                   help="also append everything the command prints, each line with its time, "
                   "and labkit's debug log, to FILE (the console then shows plain lines, no "
                   "progress bars)")
    return p


def add_command(sub, name: str, help: str, *, description: str | None = None,
                parents=(), **kw) -> argparse.ArgumentParser:
    """A command's parser: its help, the options every command takes, and the exit status
    epilog (exits.py) of its command words."""
    p = sub.add_parser(name, help=help, description=description or help[0].upper() + help[1:] + ".",
                       parents=[*parents, global_options(top=False)],
                       formatter_class=HelpFormatter, **kw)
    words = p.prog.split(" ", 1)[1]
    p.epilog = Epilog(exits.epilog(words))
    p.set_defaults(command_parser=p)
    return p


def add_group(sub, name: str, help: str, dest: str):
    """A command of subcommands (registry, station): alone it lists them."""
    p = add_command(sub, name, help)
    p.set_defaults(handler=lambda a: show_help(p))
    return p, p.add_subparsers(dest=dest, metavar="SUBCOMMAND")


def show_help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 0


def prog_of(args) -> str:
    """`labkit <command words>` of the parsed command line (the deepest command given)."""
    parser = getattr(args, "command_parser", None)
    return parser.prog if parser is not None else "labkit"


def say_error(prog: str, message: str) -> None:
    print(f"{prog}: error: {plain(str(message))}", file=sys.stderr)


def dump_json(doc) -> str:
    """One line of strict JSON: a number that is not finite (a record left open by a crash
    ends at NaN) is null."""
    import json
    import math

    def finite(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: finite(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [finite(x) for x in v]
        return v

    return json.dumps(finite(doc), default=str, allow_nan=False)


def write_output(path, text: str) -> None:
    """Write a file the user named (-o): a missing folder, a folder in its place or a
    read-only place is one error line naming it."""
    try:
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as e:
        raise LabkitError(f"cannot write {os_error_text(e) or path}") from None


def registry_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--registry", metavar="URL", help="registry URL (sqlite:///FILE, "
                   "postgresql://USER@HOST/DB); default: the station's, else "
                   "$LABKIT_HOME/registry.sqlite")
    p.add_argument("--station", help="station file whose 'registry:' key names the registry")
    return p


def registry_url(a) -> str:
    from labkit import registry

    url = registry.resolve_url(a.registry, a.station)
    registry.engine(url)            # open (and migrate) now: a bad URL fails before any work
    return url


def print_failure(command: str, o) -> None:
    say_error(f"labkit {command}", o.error)
    if o.detail:
        print(o.detail.rstrip(), file=sys.stderr)


def failure_status(outcomes) -> int:
    """0 all done; 1 an unexpected failure; 2 a session labkit could not read (or a mistake);
    4 (EXIT_CALIBRATION_FAILED) sessions read whose calibration failed or was not stored."""
    bad = [o for o in outcomes if not o.ok]
    if not bad:
        return 0
    if any(o.unexpected for o in bad):
        return 1
    return (EXIT_CALIBRATION_FAILED
            if all(o.exit_code == EXIT_CALIBRATION_FAILED for o in bad) else 2)


def warn(command: str, message: str) -> None:
    print(f"labkit {command}: warning: {plain(message)}", file=sys.stderr)


def session_inputs(command: str, paths) -> list[str]:
    """The session files among `paths` (a shell glob such as sessions/*): a folder stands for
    the .h5 files in it, anything else that is not a session file is skipped with a warning.
    None at all is an error. One file named alone is passed on as it is: what is wrong with it
    is then said by the tool that opens it, in one line."""
    from pathlib import Path

    from labkit.session.store import is_session_file

    if len(paths) == 1 and not Path(paths[0]).is_dir():
        return [str(paths[0])]
    out: list[str] = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            found = sorted(str(f) for f in path.glob("*.h5") if is_session_file(f))
            if not found:
                warn(command, f"{p}: folder holds no session files; skipped")
            out += found
        elif not path.exists():
            warn(command, f"{p}: no such file; skipped")
        elif not is_session_file(path):
            warn(command, f"{p}: not a session file; skipped")
        else:
            out.append(str(p))
    if not out:
        raise LabkitError("no session files among the inputs: " + " ".join(map(str, paths)))
    return out
