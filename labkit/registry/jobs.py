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

    def __str__(self) -> str:
        return self.path


def calibrate_job(job: CalibrateJob) -> dict:
    """{"result": the --json document, "facts": SessionFacts dict or None}."""
    from labkit.calib.run import calibrate_session
    from labkit.registry.facts import read_session_facts

    where = job.where or job.path
    res = calibrate_session(where, store=job.store_in_file, reuse=job.reuse,
                            tilt_sigma_deg=job.tilt_sigma_deg,
                            heading_sigma_deg=job.heading_sigma_deg,
                            warm_start=job.warm_start, warm_sigma_scale=job.warm_sigma_scale)
    facts = read_session_facts(where).to_dict() if job.facts else None
    return {"result": res.to_json_dict(session_path=job.path), "facts": facts}
