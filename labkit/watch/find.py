"""Which session to follow: one named, the newest in a folder, or the next one a run creates."""
from __future__ import annotations

import pathlib

from labkit.core.errors import SessionError
from labkit.session.peek import attr_of, is_session_file
from labkit.watch.follow import NotReady, open_readonly


def latest_session(folder) -> pathlib.Path:
    """The newest session in `folder`: file names start with the run's UTC start, so the
    last name in order (a same-second run's `_2` after its twin) is the latest run."""
    d = pathlib.Path(folder)
    if not d.is_dir():
        raise SessionError(f"{d}: no such folder (give the sessions folder with --out)")
    found = sorted((p for p in d.glob("*.h5") if is_session_file(p)),
                   key=lambda p: (p.name.split("_", 1)[0], p.stat().st_mtime, p.name))
    if not found:
        raise SessionError(f"{d}: the folder holds no session files")
    return found[-1]


class NextSession:
    """The first session file that appears in `folder` after this object was made; with
    `writer_pid`, only one whose writer is that process (a run's own session, when other runs
    write into the same folder)."""

    def __init__(self, folder, writer_pid: int | None = None):
        self.folder = pathlib.Path(folder)
        self.writer_pid = writer_pid
        self.skip = set(self._names())

    def _names(self):
        if not self.folder.is_dir():
            return []
        return [p.name for p in self.folder.glob("*.h5")]

    def find(self) -> pathlib.Path | None:
        for name in sorted(set(self._names()) - self.skip):
            p = self.folder / name
            try:
                f = open_readonly(p)
            except (NotReady, SessionError, OSError):
                continue                      # still being created: look again next time
            with f:
                pid = attr_of(f.attrs.get("pid", -1))
            if self.writer_pid is None or int(pid) == self.writer_pid:
                return p
            self.skip.add(name)
        return None
