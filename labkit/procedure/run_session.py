"""A run's session file: created with what the run is (software, operator, simulation, procedure,
instruments), closed with how it ended (status, reason, the safe stop's read-back, data quality).

A full disk can refuse the end record itself: it then goes beside the file
(`.labkit/<session>.end.json`) into bytes set aside when the session was created.
"""
from __future__ import annotations

import getpass
import json
import os
from datetime import datetime, timedelta, timezone
from pathlib import Path

from labkit import __version__
from labkit.procedure.options import RunResult

# The end record beside a session is written when the session itself can no longer be: on a
# full disk. Its bytes are set aside when the session is created, so it needs no new space.
RESERVE_BYTES = 16384


def run_metadata(opts, prep, sims, seed, clock, unit_note, t0_s: float) -> dict:
    """What every run's session says of itself: software, operator, mounting, simulation,
    procedure and IMU."""
    plan, station = prep.plan, prep.station
    simulated = sims is not None
    return {
        "labkit_version": __version__,
        "operator": opts.operator or _user(),
        "mounting_id": prep.mounting,
        "mounting_source": prep.mounting_source,
        "simulated": simulated,
        "sim_clock": ("virtual" if clock.virtual else f"x{clock.speed:g} wall") if simulated else None,
        "sim_seed": seed if simulated else None,
        "sim_truth": sims.truth if simulated else None,
        "procedure_path": str(prep.procedure.path),
        "procedure_source": prep.procedure.source,
        "procedure_sha256": prep.procedure.sha256,
        "procedure_name": plan.name,
        "imu_mode": plan.imu_mode,
        "nominal_rate_hz": plan.imu_rate_hz,
        "imu_port": station.imu.port,
        "imu_units": unit_note,
        # Session time 0 on the run's clock (the simulators' command log is stamped with it),
        # and a wall clock's origin on the host's monotonic clock, to place outside events.
        "clock_t0_s": t0_s,
        "clock_t0_mono_s": getattr(clock, "t0_mono_s", None),
    }


def _simulated_by(bench) -> dict:
    """What the instruments said they are: one that declared itself a labkit simulator marks
    the session simulated however it was reached (labkit.core.simulated)."""
    from labkit.core.simulated import declarations

    g = bench.gps_ident
    by = declarations(bench.imu_ident.firmware, bench.table_idn,
                      {"model": g.model, "firmware": g.firmware, "details": g.details} if g else None)
    if bench.sims is not None:
        by = {"run": "the run's own simulators", **by}
    return {"simulated": bool(by), "simulated_by": by}


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - no login name in some containers
        return "unknown"


def create_session(opts, prep, bench, seed, clock):
    """The session file, its identity written and its end record's bytes reserved; returns the
    writer and the session's time origin on the run's clock."""
    from labkit.session.writer import SessionWriter

    plan, station, sims = prep.plan, prep.station, bench.sims
    t0_s = clock.now()
    meta = run_metadata(opts, prep, sims, seed, clock, bench.unit_note, t0_s)
    meta.update(_simulated_by(bench))
    named = None
    if prep.field:
        meta.update(_field_metadata(prep, bench, t0_s))
        start = _field_start_utc(prep, t0_s)
        if prep.scenario is not None:
            # the drive's UTC is the data's (the GPS epochs'); the file is named by the day
            # it was recorded, as every other session is
            named = datetime.now(timezone.utc)
            meta["recorded_wall_utc"] = named.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    else:
        log = sims.table_log_path if sims is not None else None
        meta.update({"sim_table_log": str(Path(log).resolve()) if log else None,
                     "table_resource": station.table.resource,
                     "guardian": bench.guardian is not None})
        start = datetime.now(timezone.utc)
    writer = SessionWriter.create(prep.out, start_utc=start, procedure_name=plan.name,
                                  imu_serial=bench.imu_ident.serial, mounting_id=prep.mounting,
                                  metadata=meta, procedure_text=plan.procedure_text,
                                  station_yaml=station.snapshot_yaml(), clock=clock,
                                  gps=prep.field, name_utc=named)
    writer.set_identity(bench.imu_ident.serial, bench.imu_ident.firmware, bench.table_idn)
    if prep.field:
        g = bench.gps_ident
        writer.set_gps_identity({"kind": g.kind, "model": g.model, "firmware": g.firmware,
                                 "details": g.details})
    reserve_sidecar(writer.path)
    return writer, t0_s


def _field_start_utc(prep, t0_s: float) -> datetime:
    if prep.scenario is None:
        return datetime.now(timezone.utc)
    # A simulated drive's host clock is the simulation's: the session starts at the scenario's
    # UTC plus the world time already gone, so one seed gives one session.
    return datetime.fromtimestamp(prep.scenario.start_posix_s, timezone.utc) + timedelta(seconds=t0_s)


def _field_metadata(prep, bench, t0_s: float) -> dict:
    g, plan, sims = prep.station.gps, prep.plan, bench.sims
    lever = (sims.truth["drive"]["lever_arm_m"] if prep.scenario is not None
             else list(g.lever_arm_m))
    return {
        "sim_world_t0_s": t0_s if sims is not None else None,
        "sim_scenario": prep.scenario.name if prep.scenario is not None else None,
        "table": "none",
        "table_resource": None,
        "guardian": False,
        "gps_port": g.port,
        "gps_kind": g.kind,
        "gps_period_s": plan.gps_step.period_s if plan.gps_step is not None else None,
        "lever_arm_m": [float(v) for v in lever],
    }


def quality_summary(engine) -> dict:
    imu = engine.imu
    st = imu.stats
    t = engine.recorder.timing
    records = [s for s in engine.segments if s.kind != "warmup"]
    recorded = sum(s.n_samples for s in records)
    expected = sum(s.expected_samples for s in records)
    missing = sum(s.missing_samples for s in records)
    q = {"good_packets": st.good_packets, "bad_packets": st.bad_packets,
         "skipped_bytes": st.skipped_bytes, "samples": engine.recorder.n_samples,
         "recorded_in_segments": recorded, "expected_in_segments": round(expected),
         "loss_fraction": (missing / expected if expected else None),
         **{f"timing_{k}": v for k, v in t.to_dict().items() if k != "samples"},
         "memory": engine.recorder.memory.to_dict()}
    if engine.has_table:
        q["telemetry_rows"] = engine.poller.n
    q.update(engine.extra_quality())
    return q


def finish(writer, engine, end, prep, show=None) -> RunResult:
    """Close the session with the end record; a failure to write it (a full disk) puts the end
    record beside the file and says so in the result. `show(result)`: the console's first part
    of the end (status, the table's read-back, data quality), called at once, before the close,
    so that a console that cannot show it still has the session's event log to put it in."""
    from labkit.session.layout import sidecar_path

    stop = end.safe_stop
    q = quality_summary(engine)
    table = engine.has_table
    result = RunResult(writer.path, end.status.value, end.reason, prep.simulated,
                       table_safe=stop.confirmed if stop is not None else None,
                       table_state=(stop.summary() if stop is not None else "never commanded")
                       if table else "no table (field run)",
                       found_live=end.found_live, quality=q, procedure=prep.procedure,
                       no_table=not table, guardian_note=engine.handed_over,
                       mounting=prep.mounting, mounting_source=prep.mounting_source)
    extra = {"safe_stop": ({"confirmed": stop.confirmed, "summary": stop.summary(),
                            "attempts": stop.attempts,
                            "states": {a: {"mode": s.mode, "interlock": s.interlock}
                                       for a, s in stop.states.items()}}
                           if stop is not None else None),
             "found_live": end.found_live, "data_quality": q}
    if not table:
        extra["table"] = "none"
    if engine.write_failed_at_s is not None:
        extra["write_failed_at_s"] = engine.write_failed_at_s     # session time
    if show is not None:
        try:
            show(result)
        except Exception:  # noqa: BLE001 - the console is never a reason to leave a file open
            pass
    close_error = None
    try:
        if engine.clock_model is not None:
            writer.set_clock_model(engine.clock_model)
        writer.close(end.status.value, end.reason, end.traceback, extra=extra)
    except Exception as e:  # a full disk surfaces here: keep the end record beside the file
        close_error = e
    failed = engine.write_error or close_error
    if failed is None:
        drop_reserve(writer.path)
        return result
    # HDF5's state after a failed write can crash the interpreter's teardown (cli.entry).
    result.hdf5_write_failed = True
    why = _strip_session_path(failed, writer.path)
    on_disk = writer.flushed
    state = ("" if not table else
             f" with the table {'safe' if result.table_safe else 'NOT confirmed safe'}")
    result.error = (f"{why}; the run ended '{end.status.value}'{state}; the file holds the "
                    f"{on_disk.get('imu', 0)} IMU samples"
                    + (f" and {on_disk.get('telemetry', 0)} telemetry rows" if table else "")
                    + " written before"
                    + ("" if close_error is None else
                       f"; its end record is beside it ({sidecar_path(writer.path, 'end')}); "
                       f"`labkit repair` makes it readable if the disk cut it short"))
    if close_error is None:
        drop_reserve(writer.path)
        return result
    write_sidecar(sidecar_path(writer.path, "end"), {
        "summary": f"{end.status.value}: {end.reason}", "status": end.status.value,
        "reason": end.reason, "error": why, "rows_on_disk": on_disk, **extra})
    return result


def _strip_session_path(err: Exception, path) -> str:
    text = " ".join(str(err).split())
    head = f"{path}: "
    return text[len(head):] if text.startswith(head) else text


def _reserve_path(session: Path) -> Path:
    from labkit.session.layout import sidecar_path

    p = sidecar_path(session, "end")
    return p.with_name(p.name + ".reserve")


def reserve_sidecar(session: Path) -> None:
    p = _reserve_path(session)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "wb") as f:
            f.write(b" " * RESERVE_BYTES)
            f.flush()
            os.fsync(f.fileno())
    except OSError:
        pass                       # without it, the end record beside the file is best effort


def drop_reserve(session: Path) -> None:
    try:
        _reserve_path(session).unlink()
    except OSError:
        pass


def write_sidecar(path: Path, doc: dict) -> None:
    """Into the bytes reserved for it (a full disk has no new ones), then under its name."""
    from labkit.core.jsonconv import to_jsonable

    data = (json.dumps(to_jsonable(doc), indent=1) + "\n").encode("utf-8")
    reserve = path.with_name(path.name + ".reserve")
    try:
        if reserve.is_file() and len(data) <= reserve.stat().st_size:
            with open(reserve, "r+b") as f:
                f.write(data)
                f.truncate(len(data))
            os.replace(reserve, path)
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    except OSError:
        try:
            path.unlink(missing_ok=True)    # not a half-written record
        except OSError:
            pass


def append_events(session: Path, events) -> bool:
    """(t_s, level, message) rows added to a closed session's event log: what the console could
    not show after the session was closed (labkit.ui). False when the file would not take them."""
    import h5py
    import numpy as np

    from labkit.session import layout as L

    rows = list(events)
    if not rows:
        return True
    try:
        with h5py.File(session, "r+") as f:
            g = f[L.EVENTS.group]
            n = min(g[c.name].shape[0] for c in L.EVENTS.columns)
            cols = {"t_s": np.array([float(t) for t, _, _ in rows]),
                    "level": np.array([lv.encode() for _, lv, _ in rows],
                                      dtype=f"S{L.LEVEL_LEN}"),
                    "message": np.array([L.fit_text(m, L.MESSAGE_LEN) for _, _, m in rows],
                                        dtype=f"S{L.MESSAGE_LEN}")}
            for name, values in cols.items():
                g[name].resize(n + len(rows), axis=0)
                g[name][n:] = values
        return True
    except (OSError, KeyError, ValueError, RuntimeError):
        return False
