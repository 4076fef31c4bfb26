"""Another program filling the disk the session is written to: a world event of the simulated
lab, at an instant of its clock (`--sim-fault disk.fill_at_s=T`), so that in virtual time it
comes at the same simulated instant whatever the machine's load."""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

FILLER = ".labkit-disk-filler.bin"
# Only a file system that a reboot empties may be filled: a mistaken --out must never fill a
# laboratory's disk (the campaign mounts a small tmpfs for it).
FILLABLE = ("tmpfs", "ramfs")


def file_system_type(folder) -> str:
    """The type of the file system holding `folder` (the longest mount point above it)."""
    path = Path(folder).resolve()
    best, kind = "", "unknown"
    try:
        mounts = Path("/proc/mounts").read_text().splitlines()
    except OSError:
        return kind
    for line in mounts:
        fields = line.split()
        if len(fields) < 3:
            continue
        point = fields[1].replace("\\040", " ")
        if (path == Path(point) or Path(point) in path.parents) and len(point) > len(best):
            best, kind = point, fields[2]
    return kind


def refusal(folder) -> str | None:
    """Why the disk filler may not fill `folder` (None: it may)."""
    kind = file_system_type(folder)
    if kind in FILLABLE:
        return None
    return (f"the disk filler fills only a {' or '.join(FILLABLE)} (the sessions folder "
            f"{folder} is on {kind})")


def remove(folder) -> None:
    """The filler's file gone, when the simulated world ends."""
    try:
        (Path(folder) / FILLER).unlink()
    except OSError:
        pass


def fill(folder, leave_bytes: int) -> Path:
    """A file that takes all but `leave_bytes` of the folder's file system. The run records
    into it meanwhile, so the disk may fill before the filler is done: it then gives back
    `leave_bytes`, as if it had stopped there."""
    folder = Path(folder)
    why = refusal(folder)
    if why:
        raise OSError(errno.EPERM, why)
    free = shutil.disk_usage(folder).free
    filler = folder / FILLER
    with open(filler, "wb", buffering=0) as f:
        left = max(free - leave_bytes, 0)
        block = b"\0" * (1 << 20)
        try:
            while left > 0:
                n = f.write(block[:min(left, len(block))])
                left -= n
        except OSError as e:
            if e.errno != errno.ENOSPC:
                raise
            os.ftruncate(f.fileno(), max(f.tell() - leave_bytes, 0))
    return filler
