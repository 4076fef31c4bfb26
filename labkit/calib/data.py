"""What calibration needs from a session: samples and the reference motion per segment."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import yaml

from labkit.core.errors import SessionError
from labkit.core.site import LABSIM, Site

# A record holding less than this fraction of what its procedure asked is "incomplete": its
# estimates come from a shorter record than the procedure was designed for, and the
# convergence band is that of the planned record (labkit.calib.filter).
COMPLETE_FRACTION = 0.9


@dataclass
class Segment:
    """A stretch of record with a known reference motion of the IMU case.

    static: attitude constant at `attitude_deg`.
    rate:   yaw(t) = attitude_deg[2] + yaw_rate_dps * (t - t_start_s), roll and pitch constant.
    """

    label: str
    kind: Literal["static", "rate"]
    t_start_s: float
    t_end_s: float
    attitude_deg: tuple = (0.0, 0.0, 0.0)  # roll, pitch, yaw of the IMU case in NED at t_start_s
    yaw_rate_dps: float = 0.0


@dataclass
class CalibInput:
    t_s: np.ndarray              # (N,) sample times, seconds, increasing
    rate_dps: np.ndarray         # (N, 3) gyro x, y, z
    accel_mps2: np.ndarray       # (N, 3) accelerometer x, y, z
    segments: list = field(default_factory=list)
    site: Site = LABSIM
    nominal_rate_hz: float = 133.0
    meta: dict = field(default_factory=dict)
    # An averaged record (labkit.calib.reduce): hold[k] = sample k is its interval's mean input,
    # held over the step into it; r_weight[k] = full-rate updates its one update stands for.
    hold: np.ndarray | None = None
    r_weight: np.ndarray | None = None


@dataclass(frozen=True)
class RecordCompleteness:
    """How much of what its procedure asked a session's record holds.

    recorded_s: the calibration segments' length (static and rate); planned_s: the sum of the
    procedure's `record` steps (None when the session has no procedure, e.g. an import).
    complete: the run completed and recorded at least `min_fraction` of the plan."""

    status: str
    recorded_s: float
    planned_s: float | None
    min_fraction: float
    complete: bool
    reason: str

    @property
    def fraction(self) -> float | None:
        return self.recorded_s / self.planned_s if self.planned_s else None

    def to_dict(self) -> dict:
        return {**asdict(self), "fraction": self.fraction}


def _procedure_doc(session) -> dict:
    try:
        doc = yaml.safe_load(session.procedure_text or "")
    except yaml.YAMLError:
        return {}
    return doc if isinstance(doc, dict) else {}


def planned_record_s(session) -> float | None:
    """The sum of the procedure's `record` step durations, read from the procedure text the
    session holds; None without one."""
    steps = _procedure_doc(session).get("steps")
    if not isinstance(steps, list):
        return None
    total = 0.0
    for step in steps:
        rec = step.get("record") if isinstance(step, dict) else None
        if isinstance(rec, dict) and isinstance(rec.get("duration_s"), (int, float)):
            total += float(rec["duration_s"])
    return total or None


def procedure_mounting(session) -> dict:
    """The procedure's `mounting:` override ({tilt_sigma_deg, heading_sigma_deg}, either
    absent), or {}."""
    m = _procedure_doc(session).get("mounting")
    if not isinstance(m, dict):
        return {}
    return {k: float(v) for k, v in m.items()
            if k in ("tilt_sigma_deg", "heading_sigma_deg") and isinstance(v, (int, float))
            and not isinstance(v, bool) and math.isfinite(v) and v >= 0}


def record_completeness(session, min_fraction: float = COMPLETE_FRACTION) -> RecordCompleteness:
    t = session.imu.t_s
    t_last = float(t[-1]) if len(t) else math.nan
    recorded = 0.0
    for s in session.segments:
        if s.kind in ("static", "rate"):
            end = s.t_end_s if np.isfinite(s.t_end_s) else t_last
            if np.isfinite(end):
                recorded += max(0.0, float(end) - float(s.t_start_s))
    planned = planned_record_s(session)
    status = str(session.status)
    reasons = []
    if status != "completed":
        reasons.append(f"run {status}" + (f" ({session.reason})" if session.reason else ""))
    if planned and recorded < min_fraction * planned:
        reasons.append(f"{recorded:.0f} s recorded of the {planned:.0f} s the procedure asked "
                       f"({100 * recorded / planned:.0f} %, under {100 * min_fraction:.0f} %)")
    return RecordCompleteness(status, recorded, planned, float(min_fraction), not reasons,
                              "; ".join(reasons))


def calib_input(session, labels: list[str] | None = None, site: Site | None = None) -> CalibInput:
    """Samples and reference segments of a Session (labkit.session.store) for calibration.

    Segment choice: the given labels, else every segment of kind 'static' or 'rate'.
    Reference: IMU (roll, pitch, yaw) = table (inner, middle, outer) angles, the IMU at table
    zero having x = N, y = E, z = D; kind 'static' when all axis rates are 0, else 'rate' with
    the yaw rate of the outer axis (a turning middle or inner axis has no calibration model).
    """
    imu = session.imu
    t = imu.t_s
    t_last = float(t[-1]) if len(t) else np.nan
    segments = calib_segments(session, t_last, labels)
    # The filter starts where the reference starts: samples before the first segment (the
    # warm-up) would only let the navigation drift with nothing to hold it. A polled unit
    # asked twice within one internal sample answers the same sample twice; keep it once.
    keep = np.ones(len(t), bool)
    if segments:
        keep &= (t >= segments[0].t_start_s) & (t <= segments[-1].t_end_s)
    prev_max = np.maximum.accumulate(np.concatenate([[-np.inf], t[:-1]]))
    keep &= t > prev_max
    site, source = (site, "argument") if site is not None else (session.site, session.site_source)
    return CalibInput(
        t_s=t[keep], rate_dps=imu.rate_dps[keep], accel_mps2=imu.accel_mps2[keep],
        segments=segments, site=site, nominal_rate_hz=float(session.meta["nominal_rate_hz"]),
        meta=input_meta(session, source, len(t), int(np.count_nonzero(~(t > prev_max)))))


def calib_segments(session, t_last: float, labels: list[str] | None = None) -> list[Segment]:
    """The session's calibration segments in time order: the given labels, else every segment
    of kind 'static' or 'rate'; one left open by a crash ends at t_last."""
    path = session.path
    segs = list(session.segments)
    if labels is None:
        segs = [s for s in segs if s.kind in ("static", "rate")]
    else:
        missing = sorted(set(labels) - {s.label for s in segs})
        if missing:
            raise SessionError(f"{path}: no segment labelled {missing}; segments are "
                               f"{[s.label for s in segs]}")
        segs = [s for s in segs if s.label in labels]
    return [_segment(path, s, t_last) for s in sorted(segs, key=lambda s: s.t_start_s)]


def input_meta(session, site_source: str, recorded: int, dropped_duplicate: int) -> dict:
    return {**session.meta, "session_path": str(session.path), "status": session.status,
            "site_source": site_source, "samples_recorded": int(recorded),
            "record": record_completeness(session).to_dict(),
            "samples_dropped_duplicate": int(dropped_duplicate)}


def _segment(path, s, t_last: float) -> Segment:
    outer, middle, inner = s.rate_dps
    if middle != 0 or inner != 0:
        raise SessionError(f"{path}: segment {s.label!r} turns the middle or inner axis "
                           f"({middle:g}, {inner:g} deg/s); calibration models a yaw rate only")
    t_end = s.t_end_s if np.isfinite(s.t_end_s) else t_last   # left open by a crash
    o, m, i = s.attitude_deg
    return Segment(label=s.label, kind="static" if outer == 0 else "rate",
                   t_start_s=float(s.t_start_s), t_end_s=float(t_end),
                   attitude_deg=(float(i), float(m), float(o)), yaw_rate_dps=float(outer))
