"""One run per instrument: an exclusive lock per table resource and per IMU port, taken before
the first byte is sent. The lock is an flock on a file named after the instrument, so the kernel
releases it when its last holder dies (kill -9 included) and a run's guardian, which inherits the
descriptor, keeps holding it until it has made the table safe.
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import socket
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from labkit.core.errors import LabkitError

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


class DeviceBusy(LabkitError):
    """Another labkit run holds the instrument."""


def lock_dir() -> Path:
    d = Path(os.environ.get("LABKIT_LOCK_DIR") or Path(tempfile.gettempdir()) / "labkit-locks")
    try:
        d.mkdir(mode=0o1777, parents=True, exist_ok=True)
    except OSError as e:
        raise LabkitError(f"cannot create the instrument lock folder {d}: {e.strerror}") from None
    return d


def lock_name(kind: str, address: str) -> str:
    """One name per instrument: serial devices by their real path, VISA resources as written
    (case-folded: VISA resource strings are case-insensitive)."""
    if kind == "imu" and os.path.exists(address):
        address = os.path.realpath(address)
    return f"{kind}-{_SAFE.sub('_', address.lower()).strip('_')}.lock"


@dataclass
class DeviceLock:
    kind: str
    address: str
    path: Path
    fd: int
    ephemeral: bool = False       # a name no later run will use again: removed on release

    def release(self) -> None:
        if self.fd >= 0:
            try:
                if self.ephemeral:
                    self.path.unlink(missing_ok=True)
                os.close(self.fd)
            finally:
                self.fd = -1


def acquire(kind: str, address: str, holder: dict, ephemeral: bool = False) -> DeviceLock:
    """Lock the instrument or raise DeviceBusy naming who holds it."""
    path = lock_dir() / lock_name(kind, address)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
        except (OSError, ValueError):
            info = {}
        os.close(fd)
        who = (f"labkit run pid {info.get('pid', '?')} on {info.get('host', '?')}, procedure "
               f"{info.get('procedure', '?')}, started {info.get('start_utc', '?')}")
        raise DeviceBusy(f"the {kind} {address} is in use by {who}; nothing was sent to it") from None
    os.ftruncate(fd, 0)
    doc = {"pid": os.getpid(), "host": socket.gethostname(),
           "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **holder}
    os.pwrite(fd, json.dumps(doc).encode("utf-8"), 0)
    os.set_inheritable(fd, True)          # the guardian keeps it after a kill -9
    return DeviceLock(kind, address, path, fd, ephemeral)
