"""A throwaway PostgreSQL server for the registry tests, started from the server programs when
they are installed (Debian's `postgresql` package: /usr/lib/postgresql/N/bin) and no server is
named by LABKIT_TEST_POSTGRES_URL.

One per test process, on first use: a cluster in a temporary folder (trust authentication for
the user `labkit`, fsync off), listening on 127.0.0.1 at a free port and on a unix socket in
that folder; stopped and removed when pytest ends. As root the programs run as the `postgres`
user (initdb refuses root)."""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

PG_ENV = "LABKIT_TEST_POSTGRES_URL"
HOW_TO_GET_ONE = ("install PostgreSQL's server programs (Debian: apt-get install postgresql), "
                  "from which the tests start a throwaway server, or name one in "
                  "LABKIT_TEST_POSTGRES_URL (README, Two commands)")


def server_programs() -> Path | None:
    """The folder of initdb and pg_ctl: on PATH, else the newest /usr/lib/postgresql/N/bin."""
    on_path = shutil.which("pg_ctl")
    if on_path and shutil.which("initdb"):
        return Path(on_path).parent
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                   key=lambda p: [int(x) for x in p.split("/")[4].split(".") if x.isdigit()])
    return Path(found[-1]).parent if found else None


def free_port() -> int:
    """A loopback port nothing listens on now."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class ThrowawayServer:
    """start() -> the URL, or raises RuntimeError saying why it could not start; stop() after."""

    def __init__(self, programs: Path):
        self.programs = programs
        self.folder: Path | None = None
        self.as_user: list[str] = []

    def _run(self, *args: str, timeout: float = 120) -> None:
        cmd = [*self.as_user, str(self.programs / args[0]), *args[1:]]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if r.returncode != 0:
            tail = "\n".join((r.stdout + r.stderr).strip().splitlines()[-3:])
            raise RuntimeError(f"{args[0]} failed ({r.returncode}): {tail}")

    def start(self) -> str:
        self.folder = Path(tempfile.mkdtemp(prefix="labkit-pg-"))
        if os.geteuid() == 0:
            try:
                user = pwd.getpwnam("postgres")
            except KeyError:
                raise RuntimeError("running as root and there is no postgres user to run "
                                   "the server as") from None
            os.chown(self.folder, user.pw_uid, user.pw_gid)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        data, port = self.folder / "data", free_port()
        self._run("initdb", "-D", str(data), "-U", "labkit", "-A", "trust", "--no-sync",
                  "-E", "UTF8")
        self._run("pg_ctl", "-D", str(data), "-l", str(self.folder / "server.log"), "-w",
                  "-t", "60", "-o", f"-c listen_addresses=127.0.0.1 -p {port} "
                  f"-k {self.folder} -c fsync=off", "start")
        return f"postgresql+psycopg://labkit@127.0.0.1:{port}/postgres"

    def stop(self) -> None:
        if self.folder is None:
            return
        try:
            if (self.folder / "data" / "postmaster.pid").exists():
                self._run("pg_ctl", "-D", str(self.folder / "data"), "-m", "immediate", "-w",
                          "stop", timeout=60)
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder = None


_STARTED: dict = {}


def url_or_skip(config) -> str:
    """The server the PostgreSQL tests use: LABKIT_TEST_POSTGRES_URL's, else one started here
    (once per test process, stopped when pytest ends); skips, saying why, when neither."""
    import pytest

    named = os.environ.get(PG_ENV)
    if named:
        return named
    if not _STARTED:
        programs = server_programs()
        if programs is None:
            _STARTED.update(url=None, why=f"no PostgreSQL server: {HOW_TO_GET_ONE}")
        else:
            server = ThrowawayServer(programs)
            try:
                _STARTED.update(url=server.start(), why=None)
                config.add_cleanup(server.stop)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
                server.stop()
                _STARTED.update(url=None, why=f"the throwaway PostgreSQL server from {programs} "
                                              f"did not start: {e}")
    if _STARTED["url"] is None:
        pytest.skip(_STARTED["why"])
    return _STARTED["url"]
