"""What several commands share: the registry options, the session inputs, the failure lines."""
from __future__ import annotations

import argparse
import sys

from labkit.core.errors import LabkitError

# Leave without the interpreter's teardown: after a run has ended (nothing is left open), and
# after HDF5 failed mid-write (its teardown at exit can then crash).
_skip_teardown = False


def skip_teardown() -> None:
    global _skip_teardown
    _skip_teardown = True


def teardown_skipped() -> bool:
    return _skip_teardown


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
    print(f"labkit {command}: error: {o.error}", file=sys.stderr)
    if o.detail:
        print(o.detail.rstrip(), file=sys.stderr)


def failure_status(outcomes) -> int:
    bad = [o for o in outcomes if not o.ok]
    return 0 if not bad else 1 if any(o.unexpected for o in bad) else 2


def warn(command: str, message: str) -> None:
    print(f"labkit {command}: warning: {message}", file=sys.stderr)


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
