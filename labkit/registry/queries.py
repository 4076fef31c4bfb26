"""Reading the registry: current results (not superseded) unless history is asked for."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from labkit.registry.db import RegistryError, engine
from labkit.registry.models import Calibration, Report, ReportInput, Supersession
from labkit.registry.store import parse_utc


def _utc(t: datetime | None) -> datetime | None:
    """SQLite hands back naive datetimes; every stored time is UTC."""
    if t is None or t.tzinfo is not None:
        return t
    return t.replace(tzinfo=timezone.utc)


@dataclass
class Entry:
    """One registered calibration with its estimates and where it stands."""

    id: int
    recorded_utc: datetime
    unit_serial: int | None
    unit_model: str | None
    mounting_id: str
    operator: str | None
    procedure_name: str | None
    procedure_sha256: str
    session_path: str
    session_sha256: str
    session_run_id: str
    session_start_utc: datetime | None
    session_status: str
    session_labkit_version: str | None
    software_version: str
    test_type: str
    nominal_rate_hz: float | None
    simulated: bool
    simulated_by: dict | None              # instrument -> identity text; None: not recorded
    n_states: int | None
    n_samples: int | None
    duration_s: float | None
    convergence_time_s: float | None
    filter_config: dict
    estimates: dict                        # name -> {"quantity", "axis", "value", "sigma", "unit"}
    superseded_by: dict | None = None      # {"id", "reason", "recorded_utc", "operator"}
    supersedes: list = field(default_factory=list)
    reports: list = field(default_factory=list)    # [{"id", "index_path", "built_utc"}]

    @property
    def current(self) -> bool:
        return self.superseded_by is None

    @property
    def time_utc(self) -> datetime:
        """When the unit was calibrated: the session's start (else when it was registered)."""
        return self.session_start_utc or self.recorded_utc

    def result(self) -> dict:
        """The stored result document (`labkit calibrate --json`)."""
        return json.loads(self._result_json)

    def to_dict(self) -> dict:
        from labkit.core.jsonconv import to_jsonable

        d = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        d["current"] = self.current
        return to_jsonable(d)


_SKIP = {"filter_config_json", "result_json", "result_sha256"}


def _entry(cal: Calibration, by: dict, sup: dict, reports: dict) -> Entry:
    cols = {c.key: getattr(cal, c.key) for c in Calibration.__table__.columns if c.key not in _SKIP}
    for k in ("recorded_utc", "session_start_utc"):
        cols[k] = _utc(cols[k])
    cols["simulated_by"] = json.loads(cols["simulated_by"]) if cols["simulated_by"] else None
    e = Entry(**cols, filter_config=json.loads(cal.filter_config_json),
              estimates={x.name: {"quantity": x.quantity, "axis": x.axis, "value": x.value,
                                  "sigma": x.sigma, "unit": x.unit} for x in cal.estimates},
              superseded_by=by.get(cal.id), supersedes=sup.get(cal.id, []),
              reports=reports.get(cal.id, []))
    e._result_json = cal.result_json
    return e


def _links(s: Session, ids: list[int]) -> tuple[dict, dict, dict]:
    by, sup, reports = {}, {}, {}
    if not ids:
        return by, sup, reports
    rows = s.scalars(select(Supersession).where(
        Supersession.superseded_id.in_(ids) | Supersession.superseding_id.in_(ids)))
    for x in rows:
        link = {"reason": x.reason, "recorded_utc": _utc(x.recorded_utc), "operator": x.operator}
        by[x.superseded_id] = {"id": x.superseding_id, **link}
        sup.setdefault(x.superseding_id, []).append({"id": x.superseded_id, **link})
    for cid, rid, index, built in s.execute(
            select(ReportInput.calibration_id, Report.id, Report.index_path, Report.built_utc)
            .join(Report, Report.id == ReportInput.report_id)
            .where(ReportInput.calibration_id.in_(ids)).order_by(Report.id)):
        reports.setdefault(cid, []).append({"id": rid, "index_path": index,
                                            "built_utc": _utc(built)})
    return by, sup, reports


def calibrations(url: str, serial: int | None = None, *, history: bool = False,
                 since: datetime | str | None = None, until: datetime | str | None = None
                 ) -> list[Entry]:
    """Registered results in calibration-time order; only current ones unless history=True."""
    when = func.coalesce(Calibration.session_start_utc, Calibration.recorded_utc)
    q = select(Calibration).order_by(when, Calibration.id)
    if serial is not None:
        q = q.where(Calibration.unit_serial == serial)
    if not history:
        q = q.where(Calibration.id.not_in(select(Supersession.superseded_id)))
    for bound, op in ((since, "ge"), (until, "le")):
        if bound is not None:
            t = parse_utc(bound) if isinstance(bound, str) else bound
            q = q.where(when >= t if op == "ge" else when <= t)
    with Session(engine(url)) as s:
        cals = list(s.scalars(q))
        links = _links(s, [c.id for c in cals])
        return [_entry(c, *links) for c in cals]


def calibration(url: str, cal_id: int) -> Entry:
    with Session(engine(url)) as s:
        cal = s.get(Calibration, cal_id)
        if cal is None:
            raise RegistryError(f"no calibration {cal_id} in the registry")
        return _entry(cal, *_links(s, [cal_id]))


def session_paths(url: str, serial: int, since: str | None = None) -> list[str]:
    """Session files behind the current results of one unit (for a report from the registry)."""
    paths = []
    for e in calibrations(url, serial, since=since):
        if e.session_path not in paths:
            paths.append(e.session_path)
    if not paths:
        after = f" since {since}" if since else ""
        raise RegistryError(f"the registry holds no current calibration of unit {serial}{after}")
    return paths
