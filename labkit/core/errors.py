"""Errors a user can act on. The CLI prints these as one clear message, never a traceback."""
from __future__ import annotations

from labkit.core.status import EXIT_CALIBRATION_FAILED


class LabkitError(Exception):
    """Base of every error that is the user's or the lab's to fix."""


class ConfigError(LabkitError):
    """A station or procedure file is wrong; names the file, line and field."""

    def __init__(self, file: str, line: int | None, field: str, message: str):
        self.file, self.line, self.field, self.message = file, line, field, message
        where = f"{file}:{line}" if line else file
        super().__init__(f"{where}: {field}: {message}" if field else f"{where}: {message}")


class InstrumentError(LabkitError):
    """An instrument did not answer as expected; names the port or resource."""


class ImuError(InstrumentError):
    pass


class ImuTimeout(ImuError):
    pass


class LinkLost(InstrumentError):
    """The stream from an instrument stopped or its port closed mid-run."""


class GpsError(InstrumentError):
    """A GPS receiver refused a command (NAK) or answered outside its protocol."""


class GpsTimeout(GpsError):
    pass


class TableError(InstrumentError):
    pass


class AclError(TableError):
    """The controller answered a command with an error code (carries the controller's text)."""

    def __init__(self, resource: str, command: str, code: int, text: str):
        self.resource, self.command, self.code, self.text = resource, command, code, text
        super().__init__(f"{resource}: controller rejected {command!r}: error {code}: {text}")


class EnvelopeError(TableError):
    """A demand lies outside the station's envelope; nothing was sent."""


class TableFault(TableError):
    """An axis interlock opened on a fault (velocity trip, tracking error, e-stop)."""


class SessionError(LabkitError):
    """A session file is missing, truncated or not a labkit session."""


class CalibrationError(SessionError):
    """A session that was read, but its calibration failed or could not be stored (nothing to
    calibrate, every record refused, an estimator that gave up, a result HDF5 would not take);
    names the session. `labkit calibrate` and the calibration at the end of `labkit run` then
    exit with EXIT_CALIBRATION_FAILED (labkit.core.status)."""

    exit_code = EXIT_CALIBRATION_FAILED
