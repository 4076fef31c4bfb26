"""-v, -q and --log-file: labkit's log on the error stream at the level asked, and everything
the command prints copied, line by line with its time, into the log file."""
from __future__ import annotations

import contextlib
import logging
import re
import sys
import time

from labkit.core.errors import LabkitError
from labkit.core.wording import os_error_text

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class _Lines:
    """Writes to the log file one stamped line per line of text (terminal codes taken out;
    a line redrawn with carriage returns logged as it was last drawn). A log that cannot be
    written is given up, never the command's output."""

    def __init__(self, f, tag: str):
        self.f, self.tag, self.partial = f, tag, ""

    def add(self, text: str) -> None:
        if self.f is None:
            return
        self.partial += text
        *lines, self.partial = self.partial.split("\n")
        for line in lines:
            self.line(line)

    def line(self, line: str) -> None:
        line = _ANSI.sub("", line).rsplit("\r", 1)[-1]
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        try:
            self.f.write(f"{stamp} {self.tag} {line}\n")
            self.f.flush()
        except (OSError, ValueError):
            self.f = None

    def close(self) -> None:
        if self.partial:
            self.line(self.partial)
            self.partial = ""


class _Tee:
    """A console stream that also goes to the log. It says it is no terminal, so rich draws
    plain lines (no progress bars) that read the same in the file; the rest is the stream's."""

    def __init__(self, stream, lines: _Lines):
        self._stream, self._lines = stream, lines

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        self._lines.add(text)
        return n

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name):
        return getattr(self._stream, name)


class _ToLines(logging.Handler):
    def __init__(self, lines: _Lines):
        super().__init__(logging.DEBUG)
        self.lines = lines

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.line(f"{record.levelname.lower()} {record.name}: {record.getMessage()}")
        except Exception:   # noqa: BLE001 - a log record must never break the command
            pass


@contextlib.contextmanager
def log_to(log_file: str | None, verbose: int, quiet: bool, prog: str, argv=None):
    """labkit's loggers on stderr as `labkit <command>: warning: ...` (info with -v, debug with
    -vv, errors only with -q) and, with log_file, every level of them and both console streams
    into the file."""
    logger = logging.getLogger("labkit")
    level = (logging.ERROR if quiet else logging.DEBUG if verbose >= 2
             else logging.INFO if verbose == 1 else logging.WARNING)
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(level)
    console.setFormatter(logging.Formatter(f"{prog}: %(levelname)s: %(message)s"))
    console.addFilter(_lowercase_level)
    saved = (logger.level, logger.propagate, list(logger.handlers))
    logger.handlers, logger.propagate = [console], False
    logger.setLevel(logging.DEBUG if log_file else level)
    f, streams = None, (sys.stdout, sys.stderr)
    try:
        if log_file:
            try:
                f = open(log_file, "a", encoding="utf-8")
            except OSError as e:
                raise LabkitError(f"--log-file: cannot write {os_error_text(e) or log_file}") \
                    from None
            out, err = _Lines(f, "out"), _Lines(f, "err")
            out.line("labkit " + " ".join(map(str, sys.argv[1:] if argv is None else argv)))
            logger.addHandler(_ToLines(err))
            sys.stdout, sys.stderr = _Tee(sys.stdout, out), _Tee(sys.stderr, err)
            console.setStream(sys.stderr._stream)
        yield
    finally:
        if f is not None:
            for s in (sys.stdout, sys.stderr):
                if isinstance(s, _Tee):
                    s._lines.close()
            sys.stdout, sys.stderr = streams
            f.close()
        logger.setLevel(saved[0])
        logger.propagate = saved[1]
        logger.handlers = saved[2]


def _lowercase_level(record: logging.LogRecord) -> bool:
    record.levelname = record.levelname.lower()
    return True
