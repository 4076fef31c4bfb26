"""Writing into a closed session, whole or not at all (`rewritten`, `whole_group`): what
labkit adds after a run (calibration results, compensated samples, a GPS import) goes into a
copy of the file that replaces it in one step, because HDF5 cannot take back a group half
written and a full disk or a kill can leave its metadata half flushed."""
from __future__ import annotations

import contextlib
import fcntl
import os
import pathlib
import shutil
import sys
import traceback

import h5py

from labkit.core.errors import SessionError
from labkit.session import layout as L
from labkit.session.superblock import clear_flags
from labkit.session.writer import disk_full_reason

PARTIAL_PREFIX = ".partial-"      # a result being written (format 2.1 files): never whole
REWRITE_MARGIN_BYTES = 16 << 20   # room kept free beyond the copy and what is added to it


@contextlib.contextmanager
def whole_group(path, parent: str, name: str, what: str):
    """A new group `<parent>/<name>` ("" for the root) written into a closed session whole or
    not at all (rewritten); an existing one is never overwritten."""
    with whole_groups(path, parent, [name], what) as groups:
        yield groups[0]


@contextlib.contextmanager
def whole_groups(path, parent: str, names, what: str):
    """New groups `<parent>/<name>`, one per name, written in one rewrite (one copy), all of
    them whole or none."""
    with rewritten(path, what) as f:
        top = f.require_group(parent) if parent else f
        groups = []
        for name in names:
            if name in top:
                raise SessionError(f"{path}: {parent + '/' if parent else ''}{name} exists; "
                                   "not overwriting")
            if PARTIAL_PREFIX + name in top:        # an older labkit's write cut short
                del top[PARTIAL_PREFIX + name]
            groups.append(top.create_group(name))
        yield groups


@contextlib.contextmanager
def rewritten(path, what: str, adds_bytes: int = 0):
    """Change a closed session all at once or not at all. The block is given an h5py.File (r+)
    of a copy of the session beside it (`.<file>.partial-<pid>`, no .h5 suffix, so no glob of
    sessions takes it); when the block ends the copy replaces the session in one step
    (os.replace). An error in the block, a full disk, an HDF5 refusal or a kill leaves the
    session as it was: HDF5 cannot undo a half-written group, a rename of a whole file can.
    Meanwhile the session is locked the way HDF5 locks it, so another writer (or an h5py open
    without labkit's lock-free look) makes this fail rather than be lost. A session still being
    recorded is refused; a killed writer's consistency flags are cleared on the copy. Errors
    name the session and `what` was being written."""
    from labkit.session.store import SessionStore

    path = pathlib.Path(path)
    s = SessionStore.open(path, results=False, lazy_imu=True)
    if s.status == L.RUNNING:
        raise SessionError(f"{path}: the run is still being recorded; write {what} after it "
                           "closes")
    folder = path.resolve().parent
    if not os.access(path, os.W_OK) or not os.access(folder, os.W_OK):
        raise SessionError(f"{path}: read-only (the file or its folder): cannot store {what}; "
                           "copy the session somewhere writable")
    need = path.stat().st_size + adds_bytes + REWRITE_MARGIN_BYTES
    free = shutil.disk_usage(folder).free
    if free < need:
        raise SessionError(f"{path}: cannot store {what}: {free / 1e6:.0f} MB free in {folder}, "
                           f"{need / 1e6:.0f} MB needed (the session is rewritten as a copy)")
    tmp = folder / f".{path.name}.partial-{os.getpid()}"
    lock = open(path, "rb")
    hooks = sys.unraisablehook, sys.excepthook
    sys.unraisablehook, sys.excepthook = _h5py_frees_left_unsaid(*hooks)
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SessionError(f"{path}: cannot store {what}: another program has the file "
                               "open (an HDF5 lock); close it and try again") from None
        try:
            shutil.copyfile(path, tmp)
            if s.flags_set:
                clear_flags(tmp)
            with h5py.File(tmp, "r+") as f:
                yield f
            with open(tmp, "rb+") as t:
                os.fsync(t.fileno())
            os.replace(tmp, path)
            _fsync_folder(folder)
        except BaseException as e:
            tmp.unlink(missing_ok=True)
            if isinstance(e, (OSError, RuntimeError)):      # h5py raises either
                why = disk_full_reason(e)
                err = SessionError(f"{path}: cannot store {what}: "
                                   + (f"disk full ({why})" if why else str(e)))
                # HDF5 keeps what it could not write and tries again as the process ends,
                # which can crash it: the command line then leaves without that teardown
                err.hdf5_write_failed = True        # type: ignore[attr-defined]
                raise err from e
            raise
    finally:
        sys.unraisablehook, sys.excepthook = hooks
        lock.close()


def _h5py_frees_left_unsaid(unraisable, excepthook):
    """sys.unraisablehook and sys.excepthook that drop what h5py prints of objects it could not
    free (their last writes failed; the copy they belong to is thrown away) and pass on
    everything else."""
    def freeing(exc, where) -> bool:
        return isinstance(exc, (OSError, RuntimeError)) and "h5py" in repr(where)

    def on_unraisable(u):
        if not freeing(u.exc_value, u.object):
            unraisable(u)

    def on_except(kind, exc, tb):
        frames = traceback.extract_tb(tb) if tb is not None else []
        if not freeing(exc, [f.filename for f in frames[-1:]]):
            excepthook(kind, exc, tb)
    return on_unraisable, on_except


def _fsync_folder(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
