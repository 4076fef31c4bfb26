"""Plain-text views of registry entries for the command line."""
from __future__ import annotations

from labkit.registry.queries import Entry

AXES = ("x", "y", "z")


def _t(t) -> str:
    return "—" if t is None else t.strftime("%Y-%m-%d %H:%M")


def _vec(e: Entry, q: str, fmt: str) -> str:
    vals = [e.estimates.get(f"{q}_{a}", {}).get("value") for a in AXES]
    return " ".join("—" if v is None else format(v, fmt) for v in vals)


def format_list(entries: list[Entry], history: bool = False) -> str:
    if not entries:
        return "no calibration in the registry" + ("" if history else " (current results)")
    head = (f"{'id':>5}  {'calibrated (UTC)':<16}  {'serial':>9}  {'data':<9} {'mount':<6} {'series':<22}"
            f"{'accel bias x y z (m/s^2)':<34}{'gyro drift x y z (deg/s)':<31}")
    if history:
        head += "status"
    lines = [head]
    for e in entries:
        rate = f"{e.nominal_rate_hz:g} Hz" if e.nominal_rate_hz else "?"
        row = (f"{e.id:>5}  {_t(e.time_utc):<16}  {e.unit_serial if e.unit_serial is not None else '—':>9}"
               f"  {'SIMULATED' if e.simulated else 'hardware':<9} {e.mounting_id[:6]:<6} "
               f"{(e.test_type + ' / ' + rate)[:21]:<22}"
               f"{_vec(e, 'accel_bias', '+.5f'):<34}{_vec(e, 'gyro_drift', '+.5f'):<31}")
        if history:
            row += "current" if e.current else f"superseded by {e.superseded_by['id']}"
        lines.append(row)
    return "\n".join(lines)


def _simulated_by(e: Entry) -> str:
    if not e.simulated_by:
        return "the run's own simulators (registered before labkit kept what answered)"
    return "; ".join("the run's own simulators" if k == "run" else f"{k} identified as {v!r}"
                     for k, v in e.simulated_by.items())


def format_entry(e: Entry) -> str:
    lines = [f"calibration {e.id}: IMU SN {e.unit_serial} ({e.unit_model or 'model unknown'}), "
             f"mounting {e.mounting_id}, {'current' if e.current else 'SUPERSEDED'}",
             f"  calibrated      {_t(e.time_utc)} UTC (registered {_t(e.recorded_utc)} by labkit "
             f"{e.software_version})",
             f"  session         {e.session_path}",
             f"  session sha256  {e.session_sha256}  (run {e.session_run_id}, {e.session_status}, "
             f"recorded by labkit {e.session_labkit_version or '?'}"
             f"{', simulated' if e.simulated else ''})",
             *([f"  simulated       {_simulated_by(e)}"] if e.simulated else []),
             f"  procedure       {e.procedure_name or '—'}  sha256 {e.procedure_sha256}",
             f"  operator        {e.operator or '—'}",
             f"  test            {e.test_type} at {e.nominal_rate_hz or '?'} Hz, {e.n_samples} samples, "
             f"{(e.duration_s or 0):.1f} s, {e.n_states} states, convergence "
             + ("not reached" if e.convergence_time_s is None else f"{e.convergence_time_s:.1f} s"),
             f"  {'estimate':<20}{'value':>16}{'1-sigma':>14}  unit"]
    for name, x in e.estimates.items():
        v = "—" if x["value"] is None else f"{x['value']:+.6g}"
        s = "—" if x["sigma"] is None else f"{x['sigma']:.3g}"
        lines.append(f"  {name:<20}{v:>16}{s:>14}  {x['unit']}")
    if e.superseded_by:
        b = e.superseded_by
        lines.append(f"  superseded by {b['id']} on {_t(b['recorded_utc'])}: {b['reason']}")
    for s in e.supersedes:
        lines.append(f"  supersedes {s['id']} ({_t(s['recorded_utc'])}): {s['reason']}")
    for r in e.reports:
        lines.append(f"  in report {r['id']} ({_t(r['built_utc'])}): {r['index_path']}")
    return "\n".join(lines)
