"""The run's side of the guardian process (labkit.instruments.guardian): started early so its
start-up overlaps the run's, told to connect once the run will use the table, told the session,
and at the end dismissed (the table is safe) or left to stop the table itself."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from labkit.core.errors import TableError


class Guardian:
    """The run's side of the guardian process (labkit.instruments.guardian)."""

    resource: str                 # the controller it watches, set by spawn

    def __init__(self, proc):
        self.proc = proc

    @classmethod
    def start(cls, station, resource, plan, out: Path, sims, held) -> "Guardian":
        g = cls.spawn(station, resource, plan, out, sims, held)
        g.open()
        g.wait_ready()
        return g

    @classmethod
    def spawn(cls, station, resource, plan, out: Path, sims, held) -> "Guardian":
        """Start the process; it opens its connection while the run gets on (wait_ready)."""
        framing = "tcp" if station.is_simulated_table else station.table.framing
        cfg = {"resource": resource, "framing": framing,
               "tcp_length_byteorder": station.table.tcp_length_byteorder,
               "axes": {a: lim.model_dump() for a, lim in station.axis_configs().items()},
               "safe_stop_lines": list(plan.safe_stop_acl), "run_pid": os.getpid(),
               "sessions_dir": str(out)}
        fds = [lock.fd for lock in held]
        if sims is not None and sims.stdin_fd is not None:
            fds.append(sims.stdin_fd)             # the simulators live as long as we both do
        proc = subprocess.Popen([sys.executable, "-m", "labkit.instruments.guardian", "--json",
                                 json.dumps(cfg)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True, start_new_session=True, pass_fds=fds)
        g = cls(proc)
        g.resource = resource
        return g

    def open(self) -> None:
        """The run will use the table: the guardian connects to it (wait_ready says it did)."""
        self._say("open")

    def wait_ready(self) -> None:
        line = self.proc.stdout.readline()
        try:
            hello = json.loads(line)
        except ValueError:
            hello = {"ready": False, "error": line.strip() or "no answer"}
        if not hello.get("ready"):
            self.proc.kill()
            raise TableError(f"{self.resource}: the guardian could not open its own connection "
                             f"to the controller ({hello.get('error')}); not starting (station "
                             f"table.guardian: none runs without one)")

    def tell_session(self, path) -> None:
        self._say(f"session {path}")

    def _say(self, line: str) -> None:
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except OSError:
            pass

    def dismiss(self) -> None:
        """The run ended with the table safe: the guardian leaves without acting."""
        self._say("bye")
        self.release()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def release(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
