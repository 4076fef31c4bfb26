"""Library wording in plain words. An error a user can act on often carries the text of the
library that noticed it (the OS's `[Errno 2] ...`, HDF5's `Unable to synchronously open file
(...)`, the JSON decoder's `Extra data: line 2 column 1 (char 14464)`, SQLAlchemy's
`(sqlite3.DatabaseError) ... (Background on this error at: ...)`): `plain` says the same in
the words of the error line, keeping what matters (the reason, the line and column)."""
from __future__ import annotations

import errno
import re

# HDF5's reason inside its parentheses -> what it means for the user
_HDF5_REASONS = (
    (re.compile(r"file signature not found"), "not an HDF5 file"),
    (re.compile(r"truncated file.*"), "the file is truncated (cut short)"),
    (re.compile(r"object header message is too large"), "too large for an HDF5 attribute"),
    (re.compile(r"name already exists"), "the name is taken"),
    (re.compile(r"unable to lock file.*"), "another program holds the file open"),
)
_H5_OPEN = re.compile(
    r"(?:\[Errno \d+\] )?Unable to (?:synchronously )?(open|create) file "
    r"\(unable to (?:open|create|lock) file: name = '[^']*', errno = \d+, "
    r"error message = '([^']*)'(?:, flags = (\d+))?[^)]*\)")
_H5_OTHER = re.compile(r"(?:\[Errno \d+\] )?Unable to (?:synchronously )?(\w+) (\w+)"
                       r"(?: \(([^()]*(?:\([^()]*\))?[^()]*)\))?")
_OS = re.compile(r"\[Errno (\d+)\] ([^:\n]+?)(?:: '((?:[^'\\]|\\.)*)')?(?=$|[;,)\n]|: )")
_JSON_EXTRA = re.compile(r"Extra data: line (\d+) column \d+ \(char \d+\)")
_JSON_AT = re.compile(r"([A-Z][^:\n]*): line (\d+) column (\d+) \(char \d+\)")
_SQLA = re.compile(r"\((?:sqlite3|psycopg2?|sqlalchemy)(?:\.\w+)*\.\w+\) ")
_SQLA_TAIL = re.compile(r"\s*\(Background on this error at: [^)]*\)")
_SQLA_SQL = re.compile(r"\s*\[SQL: .*", re.S)


def _hdf5_reason(reason: str) -> str:
    for pattern, says in _HDF5_REASONS:
        if pattern.search(reason):
            return says
    return reason


def plain(text: str) -> str:
    """`text` with the libraries' own phrasing replaced by plain words."""
    def h5_open(m: re.Match) -> str:
        verb, reason, flags = m.group(1), m.group(2).lower(), m.group(3)
        writing = verb == "create" or (flags is not None and int(flags) & 1)
        return f"cannot {verb} the file{' for writing' if writing and verb == 'open' else ''}: {reason}"

    def h5_other(m: re.Match) -> str:
        verb, what, reason = m.group(1), m.group(2), m.group(3)
        return f"cannot {verb} the {what}" + (f": {_hdf5_reason(reason)}" if reason else "")

    def os_error(m: re.Match) -> str:
        name = m.group(3)
        said = m.group(2).lower()
        if name and name not in text.replace(m.group(0), ""):
            return f"{said}: {name}"
        return said

    text = _H5_OPEN.sub(h5_open, text)
    text = _H5_OTHER.sub(h5_other, text)
    text = _OS.sub(os_error, text)
    text = _JSON_EXTRA.sub(lambda m: f"more than one JSON document (the next begins on line "
                                     f"{m.group(1)})", text)
    text = _JSON_AT.sub(lambda m: f"not JSON at line {m.group(2)}, column {m.group(3)} "
                                  f"({m.group(1)[0].lower() + m.group(1)[1:]})", text)
    text = _SQLA_SQL.sub("", _SQLA_TAIL.sub("", _SQLA.sub("", text)))
    return text


def os_error_text(e: OSError) -> str | None:
    """An OSError about a named file, as `FILE: what is wrong` (None: it names no file)."""
    if not e.filename:
        return None
    name = str(e.filename)
    if e.errno == errno.ENOENT:
        said = "no such file or folder"
    elif e.errno == errno.EISDIR:
        said = "a folder, where a file belongs"
    elif e.errno == errno.ENOTDIR:
        said = "a path through something that is not a folder"
    elif e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        said = "not allowed (read-only, or not yours to change)"
    elif e.errno == errno.ENOSPC:
        said = "the disk is full"
    else:
        said = plain(e.strerror or str(e)).lower()
    return f"{name}: {said}" + (f" (and {e.filename2})" if e.filename2 else "")
