"""Calibrate a session, put together once: the session opened once through SessionStore, the
calibration input built once and the model decided once (labkit.calib.full_run.calibrate_opened),
what is new stored once, and the registry's facts and the model file from the same in-memory
result. `labkit calibrate` runs `calibrate_job` (one per session, through labkit.core.fleet);
labkit.calib does the numerics on the opened session and never opens a file.
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass

from labkit.calib import run
from labkit.calib.full_run import SessionCalibration, calibrate_opened
from labkit.calib.model_file import save_model
from labkit.calib.noise import NoiseRequest
from labkit.calib.result import CalibResult
from labkit.calib.unit_model import UnitModel, compensated
from labkit.core.errors import LabkitError, SessionError
from labkit.core.jsondoc import read_json_document
from labkit.registry.facts import session_facts
from labkit.session.compensated import add_compensated
from labkit.session.store import SessionStore, is_session_file


def open_for_calibration(path):
    """The Session, its IMU samples in memory; a long record's left in the file (LazyImu).
    The file is opened once."""
    return SessionStore.open(path, lazy_above=run.LONG_RECORD_SAMPLES)


def load_warm_start(source) -> CalibResult:
    """The result a warm start begins from: a session file (its stored zero-start result, or a
    fresh calibration of it) or a JSON file as `labkit calibrate --json` prints it."""
    path = pathlib.Path(source)
    if not path.is_file():
        raise SessionError(f"{path}: no such session or result file for --warm-start")
    if is_session_file(path):
        return run.calibrate_loaded(SessionStore.open(path))
    doc = read_json_document(path, "--warm-start (a session, or a result JSON of one)")
    return run.warm_start_result(doc, path)


def _warm(warm_start) -> dict:
    """calibrate_configured's warm-start arguments for a path or a CalibResult (or None)."""
    if warm_start is None:
        return {}
    if isinstance(warm_start, CalibResult):
        return {"warm_from": warm_start}
    return {"warm_from": load_warm_start(warm_start), "warm_source": str(warm_start)}


def calibrate_session(path, store: bool = False, config=None, progress=None, reuse: bool = True,
                      tilt_sigma_deg: float | None = None,
                      heading_sigma_deg: float | None = None, warm_start=None,
                      warm_sigma_scale: float = 1.0,
                      noise: NoiseRequest | None = None) -> CalibResult:
    """The bias calibration alone: open a session once, calibrate it, optionally append the
    result to it. warm_start: a session path or result JSON path (load_warm_start), or a
    CalibResult. A long record is streamed from the file instead of being read whole."""
    session = open_for_calibration(path)
    res = run.calibrate_configured(session, config, progress, reuse, tilt_sigma_deg,
                                   heading_sigma_deg, warm_sigma_scale=warm_sigma_scale,
                                   noise=noise, **_warm(warm_start))
    if store and not run.is_stored(session, res):
        store_results(path, [_bias_entry(path, res)])
    return res


def calibrate_with_model(path, mode: str = "auto", store: bool = False, reuse: bool = True,
                         with_filter: bool = True, noise: NoiseRequest | None = None,
                         progress=None, warm_start=None, **bias_kw) -> SessionCalibration:
    """calibrate_session plus the full model when the rule says it applies (labkit.calib.
    full_run.calibrate_opened), the session opened once; with store, what is new is appended."""
    return _calibrated(path, mode, store, reuse, with_filter, noise, progress, warm_start,
                       **bias_kw)[0]


def _calibrated(path, mode, store, reuse, with_filter, noise, progress, warm_start, **bias_kw):
    session = open_for_calibration(path)
    cal = calibrate_opened(session, mode, reuse, with_filter, noise, progress,
                           **_warm(warm_start), **bias_kw)
    if store:
        store_calibration(path, cal)
    return cal, session


def store_calibration(path, cal: SessionCalibration) -> list[str]:
    """Append what is new of a calibration to its session (its bias result, its full-model
    document); the names stored."""
    entries = cal.to_store(path)
    if entries:
        store_results(path, entries)
    return [e[0] for e in entries]


def _bias_entry(path, res: CalibResult) -> tuple:
    return run.result_entry(path, res)


def store_result(path, res: CalibResult, name: str | None = None) -> str:
    """Append one bias result to its session; its name."""
    entry = _bias_entry(path, res)
    store_results(path, [(name or entry[0],) + entry[1:]])
    return name or entry[0]


def store_results(path, entries) -> None:
    """(name, arrays, attrs) results appended to a session in one write (all or none); a
    session that cannot be written makes the calibration fail (CalibrationError)."""
    run.stored(lambda: SessionStore.add_results(path, entries))


def compare_integration_session(path) -> list[dict]:
    """The free-integration comparison of one static session (`--compare-integration`)."""
    why = run.too_long_to_integrate(SessionStore.open(path, lazy_imu=True))
    if why:
        raise SessionError(why)
    return run.compare_integration_loaded(SessionStore.open(path))


def compensate_session(path, ref: UnitModel) -> dict:
    """Compensate a closed session's raw samples with `ref` and store them beside the raw
    ones; returns the provenance written."""
    out, prov = compensated(SessionStore.open(path, results=False), ref)
    add_compensated(path, out.rate_dps, out.accel_mps2, prov)
    return prov


# --- `labkit calibrate`'s job, one per session (labkit.core.fleet) --------------------------
@dataclass(frozen=True)
class CalibrateJob:
    """One session to calibrate: `path` as typed (named in output), `where` as a worker opens it
    (absolute when the job may run on another host). A module-level function and a small
    frozen item, so a dask worker can import the one and unpickle the other."""

    path: str
    where: str | None = None
    store_in_file: bool = False
    reuse: bool = True
    facts: bool = False               # the registry's session facts too (after storing)
    tilt_sigma_deg: float | None = None     # mounting uncertainty overrides (labkit.calib.run)
    heading_sigma_deg: float | None = None
    warm_start: str | None = None           # session or result JSON to start from
    warm_sigma_scale: float = 1.0
    model: str = "auto"                     # full-model rule (labkit.calib.full_run)
    export_model: str | None = None         # write the full model's file here
    noise_model: str | None = None          # labkit.calib.noise (None: each estimator's default)
    noise_figures: tuple = ()               # (figure, value) pairs given on the command line

    def __str__(self) -> str:
        return self.path


def calibrate_job(job: CalibrateJob) -> dict:
    """{"result": the --json document, "facts": SessionFacts dict or None, "exported": the
    model file written or None, "warnings": [...]}: the session opened once, the registry's
    facts and the model file from the same opened session and result."""
    where = job.where or job.path
    noise = NoiseRequest(job.noise_model, dict(job.noise_figures))
    cal, session = _calibrated(where, job.model, job.store_in_file, job.reuse, True, noise,
                               None, job.warm_start, tilt_sigma_deg=job.tilt_sigma_deg,
                               heading_sigma_deg=job.heading_sigma_deg,
                               warm_sigma_scale=job.warm_sigma_scale)
    exported = None
    if job.export_model is not None:
        exported = export_model(cal, where, job.export_model, session.imu_serial)
    facts = session_facts(session, where).to_dict() if job.facts else None
    return {"result": cal.to_json_dict(session_path=job.path), "facts": facts,
            "exported": exported, "warnings": list(cal.warnings)}


def export_model(cal: SessionCalibration, session_path, out: str, serial) -> str:
    """Write the full model of a calibration to a model file (`--export-model`)."""
    if cal.model is None:
        raise LabkitError(f"{session_path}: --export-model: no full model for this session "
                          f"({cal.decision.reason})")
    return str(save_model(cal.model, out, serial=serial,
                          source={"session": str(session_path), "rule": cal.decision.reason}))
