"""`labkit repair`: make a crashed session readable by every tool, changing only what the crash
left wrong (the HDF5 consistency flags; a file a full disk cut short of its header's end)."""
from __future__ import annotations

import os
import pathlib

import h5py

from labkit.core.errors import SessionError
from labkit.session import layout as L
from labkit.session.store import SessionStore
from labkit.session.superblock import clear_flags, read_superblock


def repair_session(path) -> str:
    """Clear the HDF5 consistency flags a killed writer left set (what `h5clear -s` does), so the
    file opens normally and can take a result. Says what was needed."""
    path = pathlib.Path(path)
    padded = _pad_cut_short(path)
    try:
        s = SessionStore.open(path, results=False)
    except SessionError:
        if padded is not None:
            os.truncate(path, padded)   # leave the file exactly as it was found
        raise
    note = (f"; padded from {padded} to {read_superblock(path).eof} bytes (the disk filled "
            "before the writer's last allocation reached it)") if padded is not None else ""
    if not s.flags_set:
        what = "consistency flags clear" + (note if note else "; nothing to repair")
        return (f"{path}: {what}; {len(s.imu)} IMU samples and {len(s.segments)} segments "
                f"readable; status '{s.status}'")
    if s.status == L.RUNNING:
        raise SessionError(f"{path}: the run is still being recorded (writer alive); not touching it")
    old = clear_flags(path)
    try:
        h5py.File(path, "r").close()
    except OSError as e:
        raise SessionError(f"{path}: flags cleared but the file still does not open: {e}") from e
    return (f"{path}: cleared HDF5 consistency flags 0x{old:02x} left by a writer that never closed"
            f"{note}; {len(s.imu)} IMU samples and {len(s.segments)} segments readable; status "
            f"stays '{s.status}'")


def _pad_cut_short(path: pathlib.Path) -> int | None:
    """A writer on a full disk leaves the file shorter than the end its header claims (whether
    or not its last close went through); what it flushed is all before that point. Pad with
    zeros to the claimed end; returns the original size, or None when nothing was done (the
    caller cuts the padding off again if the file still does not open)."""
    sb = read_superblock(path)
    size = path.stat().st_size
    if size >= sb.eof:
        return None
    os.truncate(path, sb.eof)
    return size
