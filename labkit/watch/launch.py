"""Starting a watcher: `labkit watch` in this process, or `labkit run --watch`'s watcher in a
process of its own beside the run.

The run's watcher is started before the run and knows nothing of it but its output folder and
its process id: it waits for the session file that process creates there, follows it, and after
the run has ended serves the page LINGER_S longer (its own session, so a Ctrl-C or a closed
terminal meant for the run does not reach it). The run binds the listening socket itself and
hands it over, so the address it prints is the one being served; a watcher that fails to start
or dies leaves the run as it was.
"""
from __future__ import annotations

import importlib.util
import os
import pathlib
import socket
import subprocess
import sys
from dataclasses import dataclass

from labkit.core.errors import LabkitError

DEFAULT_PORT = 8350
LINGER_S = 900.0              # the run's watcher: 15 min of the finished run, then it leaves
EXTRA = "pip install 'labkit[watch]'"


def require_extras() -> None:
    """One clear line when the optional packages the page needs are not installed."""
    missing = [m for m in ("starlette", "uvicorn", "plotly") if importlib.util.find_spec(m) is None]
    if not missing:
        from labkit.watch.server import plotly_js_path
        if not plotly_js_path().is_file():
            missing = ["plotly's plotly.min.js"]
    if missing:
        raise LabkitError(f"the live view needs the watch extra: {EXTRA} "
                          f"(missing: {', '.join(missing)})")


def _bind(port: int, fallback_to_any: bool) -> socket.socket:
    from labkit.watch.server import bind

    try:
        return bind(port)
    except OSError as e:
        if fallback_to_any and port != 0:
            return bind(0)
        raise LabkitError(f"cannot listen on 127.0.0.1:{port}: {e.strerror} (another watcher? "
                          f"give --port N, or --port 0 for any free port)") from None


def watch(session=None, *, latest: bool = False, next_session: bool = False, out="sessions",
          port: int = DEFAULT_PORT, interval_s: float = 1.0, writer_pid: int | None = None,
          linger_s: float | None = None, fd: int | None = None, announce=print) -> int:
    """`labkit watch`: serve the page until Ctrl-C (or, with linger_s, until that long after
    the session ended)."""
    require_extras()
    from labkit.watch.find import latest_session
    from labkit.watch.follow import check_session
    from labkit.watch.server import Watch, serve, url_of

    chosen = sum(bool(x) for x in (session, latest, next_session))
    if chosen != 1:
        raise LabkitError("give a session file, --latest or --next (one of them)")
    if session is not None:
        path = check_session(session)
        w, what = Watch(path, interval_s=interval_s, linger_s=linger_s), str(path)
    elif latest:
        path = check_session(latest_session(out))
        w, what = Watch(path, interval_s=interval_s, linger_s=linger_s), str(path)
    else:
        w = Watch(next_in=out, writer_pid=writer_pid, interval_s=interval_s, linger_s=linger_s)
        what = f"the next session in {out}" + (f" written by pid {writer_pid}" if writer_pid else "")
    if writer_pid is not None:
        # Beside a run: the run comes first whenever the two want the same core.
        try:
            os.nice(10)
        except OSError:
            pass
    sock = socket.socket(fileno=fd) if fd is not None else _bind(port, False)
    announce(f"labkit watch: {url_of(sock)} follows {what} (read-only; Ctrl-C stops)")
    serve(w, sock)
    return 0


@dataclass(frozen=True)
class Beside:
    url: str
    pid: int
    log: pathlib.Path


def start_beside(out_dir, port: int = DEFAULT_PORT) -> Beside:
    """A watcher process for the session the calling process (a run) is about to write into
    out_dir; the port if free, else any. Its output goes to out_dir/.labkit/watch-<pid>.log."""
    require_extras()
    out = pathlib.Path(out_dir)
    side = out / ".labkit"
    side.mkdir(parents=True, exist_ok=True)
    sock = _bind(port, True)
    log_path = side / f"watch-{os.getpid()}.log"
    cmd = [sys.executable, "-m", "labkit", "watch", "--next", "--out", str(out),
           "--writer-pid", str(os.getpid()), "--linger", str(LINGER_S), "--fd", str(sock.fileno())]
    try:
        with open(log_path, "ab") as log:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    pass_fds=(sock.fileno(),), start_new_session=True)
        from labkit.watch.server import url_of
        return Beside(url_of(sock), proc.pid, log_path)
    except OSError as e:
        raise LabkitError(f"cannot start the watcher: {e}") from None
    finally:
        sock.close()
