"""labkit watch: the live, read-only page of a session."""
from __future__ import annotations

from labkit.cli.common import add_command
from labkit.cli.values import port, positive
from labkit.watch.launch import DEFAULT_PORT as WATCH_PORT


def add_watch(sub) -> None:
    w = add_command(sub, "watch", help="a live, read-only view of a session in the browser, from "
                       "the session file (127.0.0.1 only)")
    w.add_argument("session", nargs="?", help="session file (.h5): recording now, finished, or "
                   "left unclosed by a crash")
    w.add_argument("--latest", action="store_true", help="the newest session in the folder (--out)")
    w.add_argument("--next", action="store_true", help="wait for the next session that appears "
                   "in the folder (--out), then follow it")
    w.add_argument("-o", "--out", default="sessions", help="the sessions folder for --latest and "
                   "--next, as `labkit run -o` (default: %(default)s)")
    w.add_argument("--port", type=port, default=WATCH_PORT, help=f"port on 127.0.0.1 (default "
                   f"{WATCH_PORT}; 0: any free port)")
    w.add_argument("--interval", type=positive, default=1.0, metavar="S",
                   help="seconds between looks at the file (default 1)")
    w.add_argument("--writer-pid", type=int, metavar="PID", help="with --next: only a session "
                   "this process writes (labkit run --watch passes its own)")
    w.add_argument("--linger", type=positive, metavar="S", help="once the session has ended (or "
                   "the --writer-pid process is gone), serve S seconds more, then stop (default: "
                   "until Ctrl-C)")
    w.add_argument("--fd", type=int, metavar="N", help="serve on this listening socket, already "
                   "bound (labkit run --watch hands over its own)")
    w.set_defaults(handler=cmd_watch)


def cmd_watch(a) -> int:
    from labkit.watch.launch import watch

    return watch(a.session, latest=a.latest, next_session=a.next, out=a.out, port=a.port,
                 interval_s=a.interval, writer_pid=a.writer_pid, linger_s=a.linger, fd=a.fd,
                 announce=lambda line: print(line, flush=True))
