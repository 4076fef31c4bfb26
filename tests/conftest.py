import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROCEDURES = ROOT / "procedures"


def run_labkit(*args, timeout=240, cwd=None):
    """Run the labkit command line as a user would, in a fresh interpreter."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "labkit", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd or ROOT, env=env)


@pytest.fixture
def labkit_cli():
    return run_labkit


def session_of(proc) -> Path:
    """The session path: the last line `labkit run` prints, on every exit path."""
    assert proc.stdout.strip(), proc.stderr
    path = Path(proc.stdout.strip().splitlines()[-1])
    assert path.suffix == ".h5" and path.exists(), proc.stdout + proc.stderr
    return path


def sim_commands(session) -> list:
    """(simulator time, line) of every ACL line the table simulator received during the run."""
    from labkit.session.store import SessionStore

    log = Path(SessionStore.open(session).meta["metadata"]["sim_table_log"])
    assert log.exists(), log
    out = []
    for ln in log.read_text().splitlines():
        t, _, line = ln.partition("\t")
        out.append((float(t), line.strip()))
    return out


def commands_only(lines) -> list:
    """The command lines of a simulator log, queries left out (a line with a `?` asks)."""
    return [line for _, line in lines if "?" not in line]
