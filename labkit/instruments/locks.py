"""One run per instrument: an exclusive lock per table and per IMU port, taken before the first
byte is sent. The lock is an flock on a file named after the instrument, so the kernel releases
it when its last holder dies (kill -9 included) and a run's guardian, which is handed the
descriptor, keeps holding it until it has made the table safe.

A table is named by its controller, not by a string: the resource in its canonical form
(labkit.core.resource_names: board numbers, case, host names resolved), and once it has
answered `*IDN?`, by that identity too (`table-idn` locks), so one controller reached two ways
(two addresses, two interfaces) is one lock.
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
    """One name per instrument: serial devices by their real path, a table's VISA resource in
    its canonical form (a text after it, such as a simulator's tag, is kept), an identity as
    the controller gave it (case-folded)."""
    if kind in ("imu", "gps") and os.path.exists(address):
        address = os.path.realpath(address)
    elif kind == "table":
        address = canonical_address(address)
    return f"{kind}-{_SAFE.sub('_', address.lower()).strip('_')}.lock"


def canonical_address(address: str) -> str:
    """A table's resource (and any tag after it, ' (simulator pid N)') in canonical form."""
    from labkit.core.resource_names import BadResourceName, canonical

    resource, sep, tag = address.partition(" ")
    try:
        return canonical(resource) + sep + tag
    except BadResourceName:
        return address


def identity_address(idn: str) -> str:
    """The lock address of a controller's `*IDN?` answer: maker, model and serial (the
    firmware version is left out: an update does not make it another controller)."""
    fields = [f.strip() for f in idn.split(",")]
    return ",".join(fields[:3]) if len(fields) >= 3 else idn.strip()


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


def _holder_of(fd: int) -> dict:
    try:
        return json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
    except (OSError, ValueError):
        return {}


def describe_holder(info: dict) -> str:
    what = info.get("command", "run")
    proc = f", procedure {info['procedure']}" if info.get("procedure") else ""
    return (f"labkit {what} pid {info.get('pid', '?')} on {info.get('host', '?')}{proc}, "
            f"started {info.get('start_utc', '?')}")


def held_by(kind: str, address: str) -> dict | None:
    """Who holds the instrument's lock now (None: nobody living). Takes nothing."""
    path = lock_dir() / lock_name(kind, address)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _holder_of(fd) or {"pid": "?"}
    finally:
        os.close(fd)
    return None


def acquire(kind: str, address: str, holder: dict, ephemeral: bool = False,
            touched: str = "nothing was sent to it") -> DeviceLock:
    """Lock the instrument or raise DeviceBusy naming who holds it (`touched`: what this
    command had sent the instrument by then)."""
    path = lock_dir() / lock_name(kind, address)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        info = _holder_of(fd)
        os.close(fd)
        raise DeviceBusy(f"the {kind} {address} is in use by {describe_holder(info)}; "
                         f"{touched}") from None
    os.ftruncate(fd, 0)
    doc = {"pid": os.getpid(), "host": socket.gethostname(),
           "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **holder}
    os.pwrite(fd, json.dumps(doc).encode("utf-8"), 0)
    os.set_inheritable(fd, True)          # the guardian keeps it after a kill -9
    return DeviceLock(kind, address, path, fd, ephemeral)
