"""What `labkit info SESSION` prints: one page about one session."""
from __future__ import annotations

from datetime import datetime

import numpy as np

from labkit.core.simulated import origin_words
from labkit.session.store import Session, SessionStore


def summarize(path, n_events: int = 10) -> str:
    s = SessionStore.open(path, lazy_imu=True)   # a day-long record: only its times are read
    m, imu, tel = s.meta, s.imu, s.telemetry
    q, timing, clock = s.quality, s.timing, s.clock_model
    lines = [
        f"session    {m['run_id']}  ({m['format']} {m['format_version']})",
        f"file       {s.path}  [{s.open_note}]",
        f"procedure  {m['procedure_name']}   mounting {m['mounting_id']}   operator {m['operator']}"
        f"   {_origin(m)}   labkit {m['labkit_version']}",
        f"imu        SN {m['imu_serial'] if m['imu_serial'] is not None else 'unknown'}"
        f"   firmware {m.get('imu_firmware') or 'unknown'}   {s.stream_mode} at "
        f"{m['nominal_rate_hz']:g} Hz nominal",
        f"table      {m.get('table_idn') or 'unknown'}",
        f"start      {m['start_utc']}   end {m['end_utc'] or '-'}   duration {_duration(s)}",
        f"status     {s.status}" + (f": {s.reason}" if s.reason else ""),
    ]
    stop = s.end.get("safe_stop")
    if stop:
        lines.append(f"table end  {'safe: ' if stop.get('confirmed') else 'NOT CONFIRMED SAFE: '}"
                     f"{stop.get('summary', '')}")
    for kind, doc in s.sidecars.items():
        lines.append(f"{kind:<10} {doc.get('summary') or doc}")
    lines += [
        f"samples    {_rate_line(s)}",
        f"quality    {q['good_packets']} good packets, {q['bad_packets']} bad, "
        f"{q['skipped_bytes']} bytes skipped",
        "timing     " + (f"{timing.get('backward', 0)} backward, {timing.get('gaps', 0)} gaps, "
                         f"{timing.get('duplicates', 0)} duplicates, longest interval "
                         f"{1e3 * timing.get('longest_interval_s', 0.0):.1f} ms"
                         if timing else "not recorded"),
        "clock      " + (", ".join(f"{k} {v:.6g}" if isinstance(v, float) else f"{k} {v}"
                                   for k, v in sorted(clock.items()) if k != "unwrap")
                           or "not fitted"),
        *(["unwrap     " + ", ".join(f"{k} {v}" for k, v in clock["unwrap"].items() if v != "")]
          if clock.get("unwrap") else []),
        f"raw        {s.raw_nbytes} bytes in {s.raw_reads} reads",
        f"telemetry  {len(tel)} rows" + (f" ({_rate(tel.t_s):.1f} Hz)" if len(tel) > 1 else ""),
        f"segments   {len(s.segments)}",
    ]
    for g in s.segments:
        o, mi, i = g.attitude_deg
        ro, rm, ri = g.rate_dps
        lines.append(f"  {g.step_index:>3} {g.label:<20} {g.kind:<7} {g.t_start_s:9.2f} -> "
                     f"{g.t_end_s:9.2f} s  at ({o:g}, {mi:g}, {i:g}) deg"
                     f"  rate ({ro:g}, {rm:g}, {ri:g}) deg/s  {_count_in(imu.t_s, g)} samples")
    ev = s.events
    lines.append(f"events     {len(ev)}" + (f", last {min(n_events, len(ev))}:" if len(ev) else ""))
    for e in ev[-n_events:]:
        lines.append(f"  {e.t_s:9.2f} s {e.level:<7} {e.message}")
    lines.append(f"results    {len(s.results)}" + "".join(f"\n  {r.name} ({r.created_utc})"
                                                          for r in s.results))
    lines += [f"  warning: {p}" for p in s.result_problems]
    return "\n".join(lines)


def summary_document(path, n_events: int = 10) -> dict:
    """What `labkit info --json` prints: the facts of summarize's page, as data."""
    s = SessionStore.open(path, lazy_imu=True)
    m, t = s.meta, s.imu.t_s
    keys = ("run_id", "format", "format_version", "procedure_name", "mounting_id", "operator",
            "labkit_version", "imu_serial", "imu_firmware", "table_idn", "nominal_rate_hz",
            "start_utc", "end_utc", "simulated")
    return {
        "file": str(s.path), "open_note": s.open_note, **{k: m.get(k) for k in keys},
        "origin": _origin(m), "status": str(s.status), "reason": s.reason or None,
        "safe_stop": s.end.get("safe_stop"), "stream_mode": s.stream_mode,
        "sidecars": {kind: doc.get("summary") or doc for kind, doc in s.sidecars.items()},
        "imu_samples": len(t), "imu_rate_hz": _rate(t) if len(t) > 1 else None,
        "time_basis": s.imu.time_basis, "quality": dict(s.quality), "timing": dict(s.timing or {}),
        "clock_model": dict(s.clock_model or {}), "raw_bytes": s.raw_nbytes,
        "raw_reads": s.raw_reads, "telemetry_rows": len(s.telemetry),
        "segments": [{"step_index": g.step_index, "label": g.label, "kind": g.kind,
                      "t_start_s": g.t_start_s, "t_end_s": g.t_end_s,
                      "attitude_deg": list(g.attitude_deg), "rate_dps": list(g.rate_dps),
                      "samples": _count_in(t, g)} for g in s.segments],
        "events": len(s.events),
        "last_events": [{"t_s": e.t_s, "level": e.level, "message": e.message}
                        for e in s.events[-n_events:]],
        "results": [{"name": r.name, "created_utc": r.created_utc} for r in s.results],
        "result_problems": list(s.result_problems),
    }


def _count_in(t_s, seg) -> int:
    t1 = seg.t_end_s if np.isfinite(seg.t_end_s) else np.inf
    return int(np.count_nonzero((t_s >= seg.t_start_s) & (t_s <= t1)))


def _origin(m: dict) -> str:
    if "imported" in m["metadata"]:
        return "imported capture" + (" (simulated)" if m["simulated"] else "")
    return origin_words(m)


def _rate(t) -> float:
    t = np.asarray(t, dtype=float)
    return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else float("nan")


def _rate_line(s: Session) -> str:
    t = s.imu.t_s
    nominal = float(s.meta["nominal_rate_hz"])
    if len(t) < 2:
        return f"{len(t)} IMU samples"
    actual, span = _rate(t), t[-1] - t[0]
    rel = f" ({100 * (actual / nominal - 1):+.3f} %)" if np.isfinite(nominal) and nominal else ""
    return (f"{len(t)} IMU samples over {span:.2f} s: {actual:.3f} Hz actual vs {nominal:g} Hz "
            f"nominal{rel}; times from the {s.imu.time_basis}")


def _duration(s: Session) -> str:
    m = s.meta
    if m.get("end_utc"):
        t0, t1 = (datetime.strptime(m[k], "%Y-%m-%dT%H:%M:%S.%fZ") for k in ("start_utc", "end_utc"))
        return f"{(t1 - t0).total_seconds():.2f} s"
    ends = [float(d[-1]) for d in (s.imu.t_s, s.telemetry.t_s) if len(d)]
    return f"{max(ends):.2f} s recorded so far" if ends else "nothing recorded"
