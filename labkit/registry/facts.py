"""What the registry keeps about a session, read through one function (`read_session_facts`):
the only place the registry opens a session file."""
from __future__ import annotations

import hashlib
import pathlib
from dataclasses import asdict, dataclass

BLOCK_BYTES = 1 << 20


@dataclass(frozen=True)
class SessionFacts:
    path: str                         # absolute
    sha256: str                       # of the file as it is when read
    run_id: str
    unit_serial: int | None
    unit_model: str | None
    mounting_id: str
    operator: str | None
    procedure_name: str | None
    procedure_sha256: str             # of the procedure text recorded in the session
    labkit_version: str | None        # that recorded the session
    status: str
    start_utc: str | None             # ISO 8601
    test_type: str                    # "static" or "yaw R deg/s" (as the report groups them)
    nominal_rate_hz: float | None
    simulated: bool
    simulated_by: dict | None = None      # instrument -> identity text (labkit.core.simulated)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SessionFacts":
        return cls(**d)


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(BLOCK_BYTES), b""):
            h.update(block)
    return h.hexdigest()


def text_sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _model(firmware: str | None) -> str | None:
    """The unit's model is the first word of its identification (e.g. 'IMU400CD-200')."""
    words = (firmware or "").split()
    return words[0] if words else None


def read_session_facts(path) -> SessionFacts:
    from labkit.session.store import SessionStore

    p = pathlib.Path(path).resolve()
    return session_facts(SessionStore.open(p, results=False, lazy_imu=True), p)  # no samples


def session_facts(s, path) -> SessionFacts:
    """The facts of an opened session (its file at `path` hashed as it is now)."""
    from labkit.report.build import test_type

    p = pathlib.Path(path).resolve()
    meta, status, procedure_text, segments = s.meta, s.status, s.procedure_text, s.segments
    rate = meta.get("nominal_rate_hz")
    serial = meta.get("imu_serial")
    return SessionFacts(
        path=str(p), sha256=file_sha256(p), run_id=str(meta.get("run_id") or p.stem),
        unit_serial=None if serial is None else int(serial),
        unit_model=_model(meta.get("imu_firmware")),
        mounting_id=str(meta.get("mounting_id") or ""), operator=meta.get("operator"),
        procedure_name=meta.get("procedure_name"), procedure_sha256=text_sha256(procedure_text),
        labkit_version=meta.get("labkit_version"), status=str(status),
        start_utc=meta.get("start_utc"), test_type=test_type(segments),
        nominal_rate_hz=None if rate is None or rate != rate else float(rate),
        simulated=bool(meta.get("simulated")), simulated_by=dict(meta.get("simulated_by") or {}))


def read_station_limits(path, serial: int | None):
    """The pass limits of `serial` in the station a session recorded with, or None when the
    file is gone or unreadable (the registry outlives session folders)."""
    from labkit.core.errors import LabkitError
    from labkit.session.store import SessionStore

    try:
        s = SessionStore.open(path, results=False, lazy_imu=True)
    except (LabkitError, OSError):
        return None
    return None if s.station is None else s.station.pass_limits(serial)
