"""`labkit run` as a user runs it: a fresh interpreter, its console read line by line as it goes
(pipes, or a pseudo-terminal that is its controlling terminal), signals sent to it; then what it
left: the session, the table simulator's command log, the console's last lines."""
from __future__ import annotations

import contextlib
import fcntl
import io
import os
import re
import subprocess
import sys
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROCEDURES = ROOT / "tests" / "procedures"


def labkit_env(extra: dict | None = None) -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200", **(extra or {})}


def labkit_argv(*args) -> list[str]:
    return [sys.executable, "-m", "labkit", *map(str, args)]


def _controlling_tty():
    """In the child, after setsid: make standard input (the pty's slave) the controlling
    terminal, as a login shell's terminal is; closing the master then hangs it up."""
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


class LiveRun:
    """A `labkit` subprocess. `pty=True`: stdin, stdout and stderr are one pseudo-terminal that
    is the process's controlling terminal (it leads a session of its own)."""

    def __init__(self, *args, pty: bool = False, preexec_fn=None, cwd=ROOT, python: bool = False,
                 env: dict | None = None):
        """python=True: `args` are the interpreter's (`-c CODE ...`), not labkit's; `env`: more
        environment variables."""
        self.args = [str(a) for a in args]
        argv = [sys.executable, *self.args] if python else labkit_argv(*args)
        self.lines: list[str] = []          # stderr (pipes) or everything (pty), as it comes
        self.out_lines: list[str] = []      # stdout (pipes)
        self._cv = threading.Condition()
        self._readers: list[threading.Thread] = []
        self.master: int | None = None
        self.t_signal_mono: list[float] = []
        self.t_hangup_mono: float | None = None
        if pty:
            master, slave = os.openpty()
            attrs = termios.tcgetattr(slave)
            attrs[1] &= ~termios.ONLCR          # plain "\n" line ends from the terminal
            termios.tcsetattr(slave, termios.TCSANOW, attrs)
            self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave,
                                         stderr=slave, cwd=cwd, env=labkit_env(env),
                                         start_new_session=True, preexec_fn=_controlling_tty)
            os.close(slave)
            self.master = master
            self._start(self._read_pty, master, self.lines)
        else:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         cwd=cwd, env=labkit_env(env), text=True,
                                         preexec_fn=preexec_fn)
            self._start(self._read_pipe, self.proc.stderr, self.lines)
            self._start(self._read_pipe, self.proc.stdout, self.out_lines)

    def _start(self, target, src, sink):
        th = threading.Thread(target=target, args=(src, sink), daemon=True)
        th.start()
        self._readers.append(th)

    def _add(self, sink, line):
        with self._cv:
            sink.append(line)
            self._cv.notify_all()

    def _read_pipe(self, stream, sink):
        for line in stream:
            self._add(sink, line.rstrip("\n"))

    def _read_pty(self, fd, sink):
        buf = b""
        while True:
            try:
                data = os.read(fd, 4096)
            except OSError:            # EIO once the child side is gone, EBADF once closed
                break
            if not data:
                break
            buf += data
            *done, buf = buf.split(b"\n")
            for raw in done:
                self._add(sink, _plain(raw.decode("utf-8", "replace")))
        if buf:
            self._add(sink, _plain(buf.decode("utf-8", "replace")))

    def wait_for(self, pattern: str, timeout_s: float = 120.0) -> str:
        """The first console line matching `pattern` (a regular expression)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        k = 0
        with self._cv:
            while True:
                for line in self.lines[k:]:
                    if rx.search(line):
                        return line
                k = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    tail = "\n".join(self.lines[-20:])
                    raise TimeoutError(f"no console line matching {pattern!r}; last lines:\n{tail}")
                self._cv.wait(min(left, 0.2))

    def send(self, sig: int) -> None:
        self.t_signal_mono.append(time.monotonic())
        self.proc.send_signal(sig)

    def hang_up(self) -> None:
        """Close the terminal: the kernel sends SIGHUP to the session's leader, the run."""
        self.t_hangup_mono = time.monotonic()
        os.close(self.master)
        self.master = None

    def finish(self, timeout_s: float = 120.0) -> int:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        for th in self._readers:
            th.join(5)
        if self.master is not None:
            os.close(self.master)
            self.master = None
        return rc

    @property
    def stdout(self) -> str:
        return "\n".join(self.out_lines)

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07|\r")


def _plain(text: str) -> str:
    return _ANSI.sub("", text)


def run_labkit(*args, timeout_s: float = 240.0, preexec_fn=None,
               env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(labkit_argv(*args), capture_output=True, text=True, cwd=ROOT,
                          env=labkit_env(env), timeout=timeout_s, preexec_fn=preexec_fn)


# ================================================================ what a run leaves

def sessions_in(out_dir) -> list[Path]:
    return sorted(Path(out_dir).glob("*.h5"))


def session_in(out_dir) -> Path | None:
    found = sessions_in(out_dir)
    return found[-1] if found else None


def sim_logs_in(out_dir) -> list[Path]:
    return sorted((Path(out_dir) / ".labkit").glob("sim-table-*.log"))


def read_sim_log(path) -> list[tuple[float, str]]:
    """(simulator clock s, line) of every line the table simulator received, in order."""
    out = []
    for ln in Path(path).read_text(encoding="utf-8").splitlines():
        t, sep, line = ln.partition("\t")
        if sep:
            out.append((float(t), line.strip()))
    return out


def sim_log_of(session) -> Path:
    from labkit.session.store import SessionStore

    return Path(SessionStore.open(session).meta["metadata"]["sim_table_log"])


def end_lines(stdout: str) -> list[str]:
    """The lines `labkit run` prints at the end (labkit.ui.end): status first, the path last."""
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    for i, ln in enumerate(lines):
        if ln.startswith("status: "):
            return lines[i:]
    return []


# ================================================================ labkit in this process

def cli(argv) -> tuple[int, str, str, bool]:
    """`labkit.cli.main(argv)` here: (exit code, stdout, stderr, raised an unexpected error)."""
    from labkit.cli import main

    out, err = io.StringIO(), io.StringIO()
    raised = False
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:        # argparse
            rc = e.code if isinstance(e.code, int) else 2
        except BaseException as e:     # noqa: BLE001 - reported as "traceback" by the caller
            rc, raised = -1, True
            print(f"Traceback (most recent call last): {type(e).__name__}: {e}", file=err)
    return rc, out.getvalue(), err.getvalue(), raised


@dataclass
class Clocks:
    """Where a session's times sit on the simulators' clock (their command log's stamps)."""

    t0_s: float                     # session time 0 on the run's clock
    t0_mono_s: float | None         # a wall clock's origin on the host's monotonic clock
    speed: float | None             # None: virtual time

    def from_session(self, t_s: float) -> float:
        return self.t0_s + t_s

    def from_monotonic(self, t_mono_s: float) -> float:
        if self.t0_mono_s is None:
            raise ValueError("virtual time: a host instant has no place on the simulated clock")
        return (t_mono_s - self.t0_mono_s) * (self.speed or 1.0)


def clocks_of(session) -> Clocks:
    from labkit.session.store import SessionStore

    m = SessionStore.open(session).meta["metadata"]
    sim = m.get("sim_clock") or ""
    speed = None if sim == "virtual" else float(sim.split()[0].lstrip("x")) if sim else 1.0
    return Clocks(float(m["clock_t0_s"]), m.get("clock_t0_mono_s"), speed)


def children(pid: int) -> list[int]:
    """The child processes of `pid`, from /proc."""
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(k) for k in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
    except OSError:
        return ""
