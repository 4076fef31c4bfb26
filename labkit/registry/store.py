"""Writing to the registry: calibration results, supersessions, reports. Nothing is updated or
deleted; a new result of a session already registered supersedes the earlier one."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime, timezone

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

import labkit
from labkit.core.jsonconv import to_jsonable
from labkit.registry.db import RegistryError, engine
from labkit.registry.facts import SessionFacts
from labkit.registry.models import Calibration, Estimate, Report, ReportInput, Supersession

AXES = ("x", "y", "z")
RECALIBRATED = "recalibrated: a newer result of the same session (run {run_id})"


@dataclass(frozen=True)
class Recorded:
    id: int
    new: bool                              # False: this very result was registered before
    superseded: tuple[int, ...] = ()       # earlier results of the session it replaced


def now_utc() -> datetime:
    return datetime.now(timezone.utc)


def parse_utc(text: str | None) -> datetime | None:
    """An ISO 8601 time (a trailing Z allowed) as an aware UTC datetime; naive means UTC."""
    if not text:
        return None
    t = datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t.astimezone(timezone.utc)


def result_sha256(result_json: dict) -> str:
    """Digest of a result's numbers and configuration; the path it was computed at is left out
    so that the same result read from a moved file is the same result."""
    body = {k: v for k, v in to_jsonable(result_json).items() if k != "session"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def estimates_of(result_json: dict) -> list[dict]:
    """Every named estimate of a result: each entry {"value", "sigma", "unit"} becomes rows;
    three values are axes x, y, z (accel_bias_x ...), other lengths are numbered."""
    rows = []
    for q, v in result_json.items():
        if not (isinstance(v, dict) and "value" in v and "unit" in v):
            continue
        vals, sig = v["value"], v.get("sigma")
        if not isinstance(vals, (list, tuple)):
            rows.append({"name": q, "quantity": q, "axis": None, "value": vals, "sigma": sig,
                         "unit": v["unit"]})
            continue
        names = AXES if len(vals) == 3 else [str(i) for i in range(len(vals))]
        sigs = sig if isinstance(sig, (list, tuple)) and len(sig) == len(vals) else [None] * len(vals)
        rows += [{"name": f"{q}_{ax}", "quantity": q, "axis": ax, "value": x, "sigma": s,
                  "unit": v["unit"]} for ax, x, s in zip(names, vals, sigs)]
    return rows + _full_model_estimates(result_json.get("full_model"))


def _full_model_estimates(doc) -> list[dict]:
    """The full model's estimated parameters (batch), named full.<group>_<component>
    (full.accel_scale_factor_x, full.gyro_misalignment_xy, ...); fixed ones are left out."""
    batch = (doc or {}).get("batch") if isinstance(doc, dict) else None
    if not isinstance(batch, dict):
        return []
    rows = []
    for q, v in batch.items():
        if not (isinstance(v, dict) and "value" in v and "components" in v and v.get("estimated")):
            continue
        for comp, x, sd in zip(v["components"], v["value"], v["sigma"]):
            rows.append({"name": f"full.{q}_{comp}", "quantity": f"full.{q}", "axis": comp,
                         "value": x, "sigma": sd, "unit": v["unit"]})
    return rows


def _current_ids(s: Session, run_id: str) -> list[int]:
    gone = select(Supersession.superseded_id)
    return list(s.scalars(select(Calibration.id).where(
        Calibration.session_run_id == run_id, Calibration.id.not_in(gone)).order_by(Calibration.id)))


def record_calibration(url: str, session_facts: SessionFacts, result_json: dict) -> Recorded:
    """Register one result of one session (the dict `labkit calibrate --json` prints)."""
    f, r = session_facts, to_jsonable(result_json)
    digest = result_sha256(r)
    with Session(engine(url)) as s, s.begin():
        same = s.scalars(select(Calibration.id).where(Calibration.session_run_id == f.run_id,
                                                      Calibration.result_sha256 == digest)).first()
        if same is not None:
            return Recorded(same, False)
        earlier = _current_ids(s, f.run_id)
        cal = Calibration(
            recorded_utc=now_utc(), unit_serial=f.unit_serial, unit_model=f.unit_model,
            mounting_id=f.mounting_id, operator=f.operator, procedure_name=f.procedure_name,
            procedure_sha256=f.procedure_sha256, session_path=f.path, session_sha256=f.sha256,
            session_run_id=f.run_id, session_start_utc=parse_utc(f.start_utc),
            session_status=f.status, session_labkit_version=f.labkit_version,
            software_version=labkit.__version__, test_type=f.test_type,
            nominal_rate_hz=f.nominal_rate_hz, simulated=f.simulated,
            simulated_by=json.dumps(f.simulated_by, sort_keys=True) if f.simulated else None,
            n_states=r.get("n_states"), n_samples=r.get("n_samples"),
            duration_s=r.get("duration_s"), convergence_time_s=r.get("convergence_time_s"),
            filter_config_json=json.dumps(r.get("config") or {}, sort_keys=True),
            result_json=json.dumps(r, sort_keys=True), result_sha256=digest,
            estimates=[Estimate(**e) for e in estimates_of(r)])
        s.add(cal)
        s.flush()
        for old in earlier:
            s.add(Supersession(superseded_id=old, superseding_id=cal.id, recorded_utc=now_utc(),
                               reason=RECALIBRATED.format(run_id=f.run_id), operator=f.operator))
        return Recorded(cal.id, True, tuple(earlier))


def supersede(url: str, old_id: int, new_id: int, reason: str, operator: str | None = None) -> None:
    """Mark result old_id as replaced by new_id (a current result of the same unit)."""
    if not (reason or "").strip():
        raise RegistryError("supersede: a reason is required")
    if old_id == new_id:
        raise RegistryError(f"supersede: result {old_id} cannot supersede itself")
    with Session(engine(url)) as s, s.begin():
        old, new = s.get(Calibration, old_id), s.get(Calibration, new_id)
        for cid, cal in ((old_id, old), (new_id, new)):
            if cal is None:
                raise RegistryError(f"supersede: no calibration {cid} in the registry")
        for cid in (old_id, new_id):
            by = s.scalars(select(Supersession.superseding_id)
                           .where(Supersession.superseded_id == cid)).first()
            if by is not None:
                raise RegistryError(f"supersede: calibration {cid} is already superseded by {by}")
        if old.unit_serial != new.unit_serial:
            raise RegistryError(f"supersede: calibration {old_id} is of unit {old.unit_serial}, "
                                f"{new_id} of unit {new.unit_serial}")
        s.add(Supersession(superseded_id=old_id, superseding_id=new_id, reason=reason.strip(),
                           recorded_utc=now_utc(), operator=operator))
        try:
            s.flush()
        except IntegrityError as e:      # another writer superseded it a moment ago
            raise RegistryError(f"supersede: calibration {old_id} was superseded meanwhile") from e


def record_report(url: str, out_dir: str, index_path: str, inputs: list[dict],
                  kind: str = "repeatability") -> int:
    """Register a report built: inputs are {"session_path", "session_sha256", "calibration_id"}."""
    with Session(engine(url)) as s, s.begin():
        rep = Report(built_utc=now_utc(), out_dir=str(out_dir), index_path=str(index_path),
                     kind=kind, software_version=labkit.__version__,
                     inputs=[ReportInput(**i) for i in inputs])
        s.add(rep)
        s.flush()
        return rep.id


def record_report_folder(url: str, out_dir: str, index_path: str, sessions: list[dict]
                         ) -> tuple[int, int]:
    """Register a repeatability report from its summary.json sessions: each session's
    calibration (as shown) and the report with its inputs. Returns (report id, calibrations)."""
    from labkit.registry.facts import read_session_facts

    inputs, n = [], 0
    for s in sessions:
        facts = read_session_facts(s["path"])
        cal_id = None
        if s.get("calibration"):
            cal_id = record_calibration(url, facts, s["calibration"]).id
            n += 1
        inputs.append({"session_path": facts.path, "session_sha256": facts.sha256,
                       "calibration_id": cal_id})
    return record_report(url, out_dir, index_path, inputs), n
