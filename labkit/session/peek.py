"""What a reader needs of a session file without reading a Session: its text and attribute
values decoded, whether its writer is alive, the records kept beside it, whether a file is a
session at all. Light on purpose (no pandas): `labkit watch` follows a file with these alone,
and `labkit.session.store` builds on them.
"""
from __future__ import annotations

import json
import os
import pathlib
import socket
import time
from datetime import datetime, timezone

import numpy as np

from labkit.session import layout as L
from labkit.session.layout import sidecar_path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:                                  # a killed child not yet reaped is a zombie: dead
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def writer_state(status: str, heartbeat_utc_s: float, flushes: int, host: str, pid: int,
                 flags_set: bool, flush_interval_s: float,
                 stale_after_s: float | None = None) -> tuple[str, str]:
    """(status, why) as a reader reports it: a file that says `running` is `unclosed` when its
    consistency flags are clear (repaired), its writer's pid on this host is gone, or its
    heartbeat is older than `stale_after_s` (default max(5 s, 10 flush intervals))."""
    if status != L.RUNNING:
        return status, ""
    alive = flags_set
    if alive and host == socket.gethostname() and not _pid_alive(int(pid)):
        alive = False
    stale = stale_after_s if stale_after_s is not None else max(5.0, 10 * flush_interval_s)
    if alive and time.time() - float(heartbeat_utc_s) > stale:
        alive = False
    if alive:
        return L.RUNNING, ""
    last = (datetime.fromtimestamp(float(heartbeat_utc_s), timezone.utc).isoformat() if flushes
            else "never")
    return (L.UNCLOSED, f"never closed: its writer stopped (last flush {last}); the record up "
                        f"to that flush is kept")


def _sidecars(path: pathlib.Path) -> dict:
    out = {}
    for kind in ("guardian", "end"):
        p = sidecar_path(path, kind)
        if p.is_file():
            try:
                out[kind] = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, ValueError) as e:
                out[kind] = {"unreadable": f"{p}: {e}"}
    return out


def is_session_file(path) -> bool:
    """A cheap look (signature and format attribute) for skipping other files in a glob."""
    p = pathlib.Path(path)
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as f:
            if f.read(8) != b"\x89HDF\r\n\x1a\n":
                return False
    except OSError:
        return False
    return True


def _text(v) -> str:
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).rstrip(b"\0").decode("utf-8", errors="replace")
    return str(v)


def _attr(v):
    if isinstance(v, (bytes, np.bytes_)):
        return v.decode("utf-8")
    if isinstance(v, np.generic):
        return v.item()
    return v


# The names readers outside the session package use.
text_of, attr_of, sidecars_of, pid_alive = _text, _attr, _sidecars, _pid_alive
