"""The calibration job `labkit calibrate` hands to labkit.core.fleet: a module-level function
and a small frozen item, so a dask worker can import the one and unpickle the other."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CalibrateJob:
    """One session to calibrate: `path` as typed (named in output), `where` as a worker opens it
    (absolute when the job may run on another host)."""

    path: str
    where: str | None = None
    store_in_file: bool = False
    reuse: bool = True
    facts: bool = False               # read the registry's session facts too (after storing)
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
    model file written or None}."""
    from labkit.calib.full_run import calibrate_with_model
    from labkit.calib.noise import NoiseRequest
    from labkit.registry.facts import read_session_facts

    where = job.where or job.path
    noise = NoiseRequest(job.noise_model, dict(job.noise_figures))
    cal = calibrate_with_model(where, mode=job.model, store=job.store_in_file, reuse=job.reuse,
                               noise=noise,
                               tilt_sigma_deg=job.tilt_sigma_deg,
                               heading_sigma_deg=job.heading_sigma_deg,
                               warm_start=job.warm_start, warm_sigma_scale=job.warm_sigma_scale)
    exported = None
    if job.export_model is not None:
        exported = export_model(cal, where, job.export_model)
    facts = read_session_facts(where).to_dict() if job.facts else None
    return {"result": cal.to_json_dict(session_path=job.path), "facts": facts,
            "exported": exported, "warnings": list(cal.warnings)}


def export_model(cal, session_path, out: str) -> str:
    from labkit.calib.model_file import save_model
    from labkit.core.errors import LabkitError
    from labkit.session.store import SessionStore

    if cal.model is None:
        raise LabkitError(f"{session_path}: --export-model: no full model for this session "
                          f"({cal.decision.reason})")
    serial = SessionStore.open(session_path, lazy_imu=True, results=False).imu_serial
    return str(save_model(cal.model, out, serial=serial,
                          source={"session": str(session_path),
                                  "rule": cal.decision.reason}))
