"""`labkit report SESSION... -o DIR`: load sessions, calibrate the ones without a stored result,
analyse across mountings, and write index.html, summary.csv, summary.json and the plots.

The numbers of each session's calibration are the CalibResult's own `to_json_dict` (what
`labkit calibrate --json` prints), copied unchanged into summary.json and shown from there.
Sessions whose run did not complete, or whose record is shorter than `min_record_fraction` of
what the procedure asked, are calibrated and shown but kept out of the repeatability analysis
unless `include_incomplete` (`--include-incomplete`).
"""
from __future__ import annotations

import csv
import json
import math
import os
import pathlib
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np

import labkit
from labkit.calib.data import COMPLETE_FRACTION, record_completeness
from labkit.core.errors import ConfigError, LabkitError, SessionError
from labkit.core.jsonconv import to_jsonable
from labkit.core.station import PassLimits
from labkit.report import allan as allan_mod
from labkit.report import plots
from labkit.report.stats import AXES, Estimate, RepeatabilityLimits, analyse

CALIB_KINDS = ("static", "rate")


@dataclass
class ReportOptions:
    limits: RepeatabilityLimits = field(default_factory=RepeatabilityLimits)
    calibrate_missing: bool = True        # False: a session without a stored result is reported
    reuse_stored: bool = True             # False: calibrate every session afresh (warm starts too)
    integration: bool = True              # thesis table 4.5 cases for static sessions
    progress: bool = True                 # rich progress bar on stderr while calibrating
    allan_ci: float = allan_mod.ONE_SIGMA
    max_loss_fraction: float = 0.001      # data-quality flags
    max_rate_error_pct: float = 1.0
    workers: int = field(default_factory=lambda: min(4, os.cpu_count() or 1))  # plot processes
    fleet: object = None                  # labkit.core.fleet.FleetOptions: calibrate on a dask cluster
    include_incomplete: bool = False      # pool incomplete runs into repeatability too
    min_record_fraction: float = COMPLETE_FRACTION   # of the procedure's record time
    tilt_sigma_deg: float | None = None   # override the sessions' mounting uncertainty
    heading_sigma_deg: float | None = None

    def __post_init__(self):
        if not (isinstance(self.min_record_fraction, (int, float))
                and 0 < self.min_record_fraction <= 1):
            raise ConfigError("report options", None, "min_record_fraction",
                              f"must be in (0, 1], got {self.min_record_fraction!r}")


def _integration_rows(session, result):
    """Thesis table 4.5 cases on the static record of a session, with the calibrated biases the
    report shows (computed here: the report never writes into the sessions it reads)."""
    from labkit.calib.filter import compare_integration
    from labkit.calib.run import session_input

    data = session_input(session)
    # the record proper: from the first static segment's start to the last one's end (a
    # warm-up before it has no reference to start the integration from)
    segs = [g for g in data.segments if g.kind == "static"]
    if not segs:
        return None
    t0, t1 = min(g.t_start_s for g in segs), max(g.t_end_s for g in segs)
    k = (data.t_s >= t0) & (data.t_s <= t1)
    data.t_s, data.rate_dps, data.accel_mps2 = data.t_s[k], data.rate_dps[k], data.accel_mps2[k]
    return compare_integration(data, result)


def _too_long_to_integrate(session) -> bool:
    from labkit.calib.run import FREE_INTEGRATION_MAX_S
    from labkit.session.store import LazyImu

    t = session.imu if isinstance(session.imu, LazyImu) else session.imu.t_s
    return isinstance(t, LazyImu) or (len(t) > 1 and t[-1] - t[0] > FREE_INTEGRATION_MAX_S)


class _Say:
    """Progress lines on stderr (`report: ...`, seconds since the start), so that reading,
    fitting and drawing are never silent; a console that cannot be written stops the lines,
    not the report."""

    def __init__(self, on: bool):
        self.on, self.t0 = on, time.monotonic()

    def __call__(self, message: str) -> None:
        if not self.on:
            return
        try:
            print(f"report: {message} [{time.monotonic() - self.t0:.0f} s]", file=sys.stderr,
                  flush=True)
        except (OSError, ValueError):
            self.on = False


# --- per-session facts ---------------------------------------------------------------------
def resolve_sessions(session_paths) -> list[str]:
    """Session files in the order given; a folder stands for the *.h5 files in it. Paths are
    kept as typed (the JSON's "session" field matches `labkit calibrate --json`)."""
    if isinstance(session_paths, (str, pathlib.Path)):
        session_paths = [session_paths]
    out, seen = [], set()
    for p in session_paths:
        path = pathlib.Path(p)
        if path.is_dir():
            found = sorted(path.glob("*.h5"))
            if not found:
                raise SessionError(f"{path}: folder holds no session files (*.h5)")
            items = [str(f) for f in found]
        elif path.exists():
            items = [str(p)]
        else:
            raise SessionError(f"{path}: no such session file")
        for s in items:
            key = pathlib.Path(s).resolve()
            if key not in seen:
                seen.add(key)
                out.append(s)
    if not out:
        raise SessionError("no session files given")
    return out


def test_type(segments) -> str:
    """'static', or 'yaw R deg/s' when a calibration segment turns the outer axis."""
    rates = sorted({float(g.rate_dps[0]) for g in segments
                    if g.kind in CALIB_KINDS and g.rate_dps[0] != 0})
    return "static" if not rates else "yaw " + ", ".join(f"{r:g}" for r in rates) + " deg/s"


def data_quality(imu, quality: dict, clock: dict, nominal_rate_hz: float, status: str,
                 opts: ReportOptions) -> dict:
    """Packets, actual versus nominal rate, sample-interval jitter, host latency, verdict.
    A long record's IMU samples (LazyImu) are gone through in blocks."""
    from labkit.session.store import LazyImu

    t = imu if isinstance(imu, LazyImu) else imu.t_s
    n = len(t)
    good, bad = quality.get("good_packets", 0), quality.get("bad_packets", 0)
    q = {"good_packets": int(good), "bad_packets": int(bad),
         "skipped_bytes": int(quality.get("skipped_bytes", 0)), "n_samples": int(n),
         "loss_fraction": bad / (good + bad) if good + bad else None,
         "nominal_rate_hz": nominal_rate_hz,
         "clock_residual_rms_ms": (1e3 * clock["residual_rms_s"]
                                   if clock.get("residual_rms_s") is not None else None)}
    if n > 1 and not isinstance(t, np.ndarray):
        from labkit.report.long_record import interval_stats
        q.update(interval_stats(imu, nominal_rate_hz))
    elif n > 1:
        dt = np.diff(t)
        span = float(t[-1] - t[0])
        actual = (n - 1) / span if span > 0 else math.nan
        lat = imu.t_host_s - t
        expected = round(span * nominal_rate_hz) + 1 if nominal_rate_hz else n
        q.update({"duration_s": span, "actual_rate_hz": actual,
                  "rate_error_pct": 100 * (actual / nominal_rate_hz - 1) if nominal_rate_hz else None,
                  "dt_mean_ms": 1e3 * float(dt.mean()), "dt_jitter_ms": 1e3 * float(dt.std()),
                  "dt_max_ms": 1e3 * float(dt.max()), "dt_min_ms": 1e3 * float(dt.min()),
                  "non_increasing": int((dt <= 0).sum()),
                  "gaps": int((dt > 1.5 / nominal_rate_hz).sum()) if nominal_rate_hz else 0,
                  "missing_samples": max(0, int(expected - n)),
                  "host_latency_mean_ms": 1e3 * float(lat.mean()),
                  "host_latency_std_ms": 1e3 * float(lat.std())})
    problems = []
    if status != "completed":
        problems.append(f"run {status}")
    if q["loss_fraction"] is not None and q["loss_fraction"] > opts.max_loss_fraction:
        problems.append(f"{100 * q['loss_fraction']:.2f} % bad packets")
    if q.get("rate_error_pct") is not None and abs(q["rate_error_pct"]) > opts.max_rate_error_pct:
        problems.append(f"rate {q['rate_error_pct']:+.2f} % from nominal")
    if q.get("non_increasing"):
        problems.append(f"{q['non_increasing']} sample times not increasing")
    if q.get("gaps"):
        problems.append(f"{q['gaps']} gaps longer than 1.5 sample intervals")
    if n < 2:
        problems.append("fewer than 2 samples")
    q["problems"] = problems
    q["ok"] = not problems
    return q


def sim_truth(meta: dict) -> dict | None:
    """The simulator's turn-on biases, when the session records them."""
    truth = meta.get("sim_truth") or (meta.get("metadata") or {}).get("sim_truth")
    imu = (truth or {}).get("imu") or {}
    a, g = imu.get("bias_accel_mps2"), imu.get("bias_gyro_dps")
    if a is None or g is None:
        return None
    return {"accel_bias_mps2": [float(v) for v in a], "gyro_drift_dps": [float(v) for v in g],
            "seed": (truth or {}).get("seed")}


def _allan_record(imu, segments):
    """Mask of the samples of the longest static calibration segment (else the longest rate
    segment), and a note saying which."""
    segs = [g for g in segments if g.kind in CALIB_KINDS]
    t = imu.t_s
    if not segs:
        return np.ones(len(t), bool), "whole record (no calibration segment)"
    t_max = float(t.max()) if len(t) else 0.0

    def end(g):
        return g.t_end_s if np.isfinite(g.t_end_s) else t_max

    best = max(segs, key=lambda g: (g.kind == "static", end(g) - g.t_start_s))
    k = (t >= best.t_start_s) & (t <= end(best))
    return k, f"segment '{best.label}' ({best.kind}, {end(best) - best.t_start_s:.0f} s)"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:80] or "session"


def _allan_and_temperature(path, imu, segments, opts: ReportOptions):
    """(Allan curves, note on the record they are taken over, (t, temperature) to plot)."""
    from labkit.session.store import LazyImu

    if isinstance(imu, LazyImu):        # a long record: one axis at a time, octave taus
        from labkit.report.allan_long import long_allan_set
        from labkit.report.long_record import allan_rows, decimated
        start, stop, rec_note = allan_rows(imu, segments, CALIB_KINDS)
        curves = long_allan_set(imu, start, stop, path, ci=opts.allan_ci)
        return curves, rec_note, decimated(imu, "temp_c", plots.MAX_POINTS)
    k, rec_note = _allan_record(imu, segments)
    gyro, accel = imu.rate_dps[k], imu.accel_mps2[k]
    # A sample beyond the unit's range cannot come from the unit: the file is damaged.
    for name, x, limit in (("gyro", gyro, 1e4), ("accelerometer", accel, 1e4)):
        bad = ~np.isfinite(x) | (np.abs(x) > limit)
        if bad.any():
            i = int(np.argmax(bad.any(axis=1)))
            raise SessionError(f"{path}: imu: {name} sample {i} is {x[i].tolist()}: not a value "
                               "the IMU can produce (damaged file?)")
    curves = allan_mod.allan_set(imu.t_s[k], gyro, accel, ci=opts.allan_ci)
    return curves, rec_note, (imu.t_s, imu.temp_c)


def _load_session(path: str, opts: ReportOptions) -> dict:
    from labkit.calib.run import LONG_RECORD_SAMPLES
    from labkit.session.store import SessionStore

    # report sits below labkit.flows: it opens the session itself, once (a long record's
    # samples stay in the file), and calls the pure calib API on it
    session = SessionStore.open(path, lazy_above=LONG_RECORD_SAMPLES)
    meta, imu = session.meta, session.imu
    nominal = meta.get("nominal_rate_hz")
    nominal = float(nominal) if nominal is not None and np.isfinite(nominal) else None
    curves, rec_note, temperature = _allan_and_temperature(path, imu, session.segments, opts)
    record = record_completeness(session, opts.min_record_fraction)
    serial = meta.get("imu_serial")
    if session.station is not None:
        limits, limits_source = session.station.pass_limits(serial), "station"
        if limits == PassLimits():
            limits_source = "data sheet"
    else:
        limits, limits_source = PassLimits(), "data sheet"
    return {
        "path": path, "file": pathlib.Path(path).name, "id": meta.get("run_id") or pathlib.Path(path).stem,
        "imu_serial": meta.get("imu_serial"), "mounting_id": str(meta.get("mounting_id", "")),
        "procedure_name": meta.get("procedure_name"), "operator": meta.get("operator"),
        "imu_firmware": meta.get("imu_firmware"), "table_idn": meta.get("table_idn"),
        "stream_mode": session.stream_mode, "nominal_rate_hz": nominal,
        "simulated": bool(meta.get("simulated")), "status": session.status,
        "reason": session.reason, "start_utc": meta.get("start_utc"),
        "end_utc": meta.get("end_utc"), "labkit_version": meta.get("labkit_version"),
        "test_type": test_type(session.segments),
        "segments": [{"label": g.label, "kind": g.kind, "t_start_s": float(g.t_start_s),
                      "t_end_s": float(g.t_end_s) if np.isfinite(g.t_end_s) else None,
                      "attitude_deg": list(g.attitude_deg), "rate_dps": list(g.rate_dps)}
                     for g in session.segments],
        "events": [{"t_s": e.t_s, "level": e.level, "message": e.message}
                   for e in session.events if e.level in ("warning", "error")],
        "quality": data_quality(imu, session.quality, session.clock_model, nominal,
                                session.status, opts),
        "timing": session.timing,
        "sim_truth": sim_truth(meta),
        "record": record.to_dict(), "complete": record.complete,
        "pass_limits": limits.model_dump(), "limits_source": limits_source,
        "_pass_limits": limits,
        "allan_record": rec_note, "_allan": curves, "_session": session,
        "_temperature": temperature,
    }


# --- calibration with progress -------------------------------------------------------------
def _results(sessions: list[dict], opts: ReportOptions) -> None:
    """Attach each session's CalibResult: the stored one of the configuration the session calls
    for, else a new calibration (kept in the report only)."""
    from labkit.calib.run import same_config, config_for_session, not_for_the_table, stored_result

    todo = []
    for s in sessions:
        s["_result"], s["_warm"], s["calibration_error"] = None, None, None
        session = s["_session"]
        s["calibration_note"] = not_for_the_table(session)
        if s["calibration_note"]:
            continue
        cfg = config_for_session(session, tilt_sigma_deg=opts.tilt_sigma_deg,
                                 heading_sigma_deg=opts.heading_sigma_deg)
        s["_config"] = cfg
        try:
            found = stored_result(session)
            s["_warm"] = stored_result(session, warm=True)
        except LabkitError as e:
            s["calibration_error"] = str(e)
            continue
        if not opts.reuse_stored:
            # what this code computes from the record, not what an earlier version stored; a
            # stored warm start is redone from the fresh result, with its prior scale
            s["_redo_warm"], s["_warm"], found = s["_warm"], None, None
        if found is not None and same_config(found.config, cfg.to_dict()):
            s["_result"] = found
        if s["_result"] is None:
            if opts.calibrate_missing:
                todo.append(s)
            else:
                s["calibration_error"] = "not calibrated (run labkit calibrate)"
    if not todo:
        return
    if opts.fleet is not None and opts.fleet.distributed:
        return _results_on_cluster(todo, opts)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, log_path=False, soft_wrap=True)   # no file.py:NN, no wrapping
    with Progress(TextColumn("[bold]calibrating[/] {task.description}"), BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                  disable=not opts.progress, transient=False) as bar:
        task = bar.add_task("", total=len(todo))
        for s in todo:
            bar.update(task, description=s["file"])
            try:
                from labkit.calib.run import calibrate_loaded
                s["_result"] = calibrate_loaded(s["_session"], s["_config"], reuse=False,
                                                progress=_line_to(bar.console) if opts.progress
                                                else None)
                old_warm = s.pop("_redo_warm", None)
                if old_warm is not None:
                    ws = old_warm.warm_start or {}
                    source = s["path"] if ws.get("same_record") else ws.get("source")
                    s["_warm"] = calibrate_loaded(
                        s["_session"], s["_config"], reuse=False, warm_from=s["_result"],
                        warm_source=source, warm_sigma_scale=ws.get("sigma_scale", 1.0))
            except LabkitError as e:
                s["calibration_error"] = str(e)
            bar.advance(task)


def _line_to(console):
    # Console.log lays its line out in a table that wraps at the width (80 off a terminal)
    # whatever soft_wrap says: a plain print keeps a piped line whole.
    return lambda text: console.print(text, markup=False, highlight=False, soft_wrap=True)


def _full_models(sessions: list[dict], opts: ReportOptions, say=lambda _m: None) -> None:
    """Each session's full model: the stored one, else fitted here when its records call for
    one (labkit.calib.full_run, rule auto); kept in the report only. A session the 15-state
    filter could not calibrate shows the full model's biases instead (as labkit calibrate)."""
    from labkit.calib import full_run
    from labkit.calib.run import session_input

    for s in sessions:
        s["full_model"], s["_full_truth"], s["full_model_error"] = None, None, None
        session = s["_session"]
        if s.get("calibration_note"):
            continue
        try:
            doc = full_run.stored_full_model(session)
            if doc is None and opts.calibrate_missing:
                data = session_input(session)
                dec, fit = full_run.full_model_of_session(
                    session, data, "auto",
                    progress=lambda m, f=s["file"]: say(f"{f}: {m} (none stored)"))
                doc = fit.to_json_dict(dec.reason) if fit is not None else None
                if fit is not None and s["_result"] is None:
                    s["_result"] = full_run.bias_result_from_full(fit, data,
                                                                   s["calibration_error"])
                    s["calibration_error"] = None
            elif doc is not None and s["_result"] is None:
                data = session_input(session)
                view = full_run.ModelView(full_run.model_from_doc(doc["batch"]),
                                         full_run.session_design(data))
                s["_result"] = full_run.bias_result_from_full(view, data,
                                                               s["calibration_error"])
                s["calibration_error"] = None
        except LabkitError as e:
            s["full_model_error"] = str(e)
            continue
        s["full_model"] = doc
        if doc is not None:
            s["_full_truth"] = full_run.sim_truth_params(session)


def _results_on_cluster(todo: list[dict], opts: ReportOptions) -> None:
    """The missing calibrations as dask jobs (labkit.core.fleet): a bad session fails alone."""
    import functools

    from labkit.core import fleet

    job = functools.partial(calibrate_file, tilt_sigma_deg=opts.tilt_sigma_deg,
                            heading_sigma_deg=opts.heading_sigma_deg)
    for s, o in zip(todo, fleet.run(job, [s["path"] for s in todo],
                                    opts.fleet, name="report-calibrate")):
        s["_result"], s["calibration_error"] = (o.value, None) if o.ok else (None, o.error)


def calibrate_file(path, tilt_sigma_deg: float | None = None,
                   heading_sigma_deg: float | None = None):
    """A fleet job (labkit.core.fleet): the CalibResult, history included, of one session file,
    which is only read (opened here: report sits below labkit.flows)."""
    from labkit.calib.run import LONG_RECORD_SAMPLES, calibrate_configured
    from labkit.session.store import SessionStore

    session = SessionStore.open(os.path.abspath(path), lazy_above=LONG_RECORD_SAMPLES)
    return calibrate_configured(session, tilt_sigma_deg=tilt_sigma_deg,
                                heading_sigma_deg=heading_sigma_deg)


def _estimate(s: dict) -> Estimate | None:
    c = s.get("calibration")
    if not c:
        return None
    bi, spread = {}, {}
    for q, sensor, unit in (("accel_bias", "accel", "mps2"), ("gyro_drift", "gyro", "dps")):
        coeffs = [cv.coefficients for cv in s["_allan"][sensor]]
        if all(f"bias_instability_{unit}" in cf for cf in coeffs):
            bi[q] = [cf[f"bias_instability_{unit}"] for cf in coeffs]
            bi[q + "_ci"] = [cf[f"bias_instability_ci_{unit}"] for cf in coeffs]
            bi[q + "_floor"] = all(cf["floor_reached"] for cf in coeffs)
        wander = [allan_mod.in_run_wander(cf) for cf in coeffs]
        noise = np.asarray(c[q].get("sigma_noise") or c[q]["sigma"], float)
        mount = np.asarray(c[q].get("sigma_mounting") or np.zeros(3), float)
        # the predicted spread: the estimate's noise, the wander and the mounting, in quadrature
        spread[q] = (None if any(w is None for w in wander)
                     else np.sqrt(noise ** 2 + np.asarray(wander) ** 2 + mount ** 2))
        s.setdefault("spread", {})[q] = None if spread[q] is None else {
            "predicted": spread[q].tolist(), "wander": wander}
    return Estimate(
        session=s["id"], imu_serial=s["imu_serial"], mounting_id=s["mounting_id"],
        test_type=s["test_type"], rate_hz=s["nominal_rate_hz"] or c["nominal_rate_hz"],
        accel_bias=np.asarray(c["accel_bias"]["value"], float),
        accel_bias_sigma=np.asarray(c["accel_bias"]["sigma"], float),
        gyro_drift=np.asarray(c["gyro_drift"]["value"], float),
        gyro_drift_sigma=np.asarray(c["gyro_drift"]["sigma"], float),
        convergence_time_s=c.get("convergence_time_s"), final_nav_error=c.get("final_nav_error"),
        final_nav_sigma=c.get("final_nav_sigma"), start_utc=s.get("start_utc") or "",
        bias_instability=bi,
        accel_bias_sigma_noise=_arr(c["accel_bias"].get("sigma_noise")),
        gyro_drift_sigma_noise=_arr(c["gyro_drift"].get("sigma_noise")),
        accel_bias_sigma_mounting=_arr(c["accel_bias"].get("sigma_mounting")),
        gyro_drift_sigma_mounting=_arr(c["gyro_drift"].get("sigma_mounting")),
        accel_bias_spread=spread["accel_bias"], gyro_drift_spread=spread["gyro_drift"],
        pass_limits=s["_pass_limits"], limits_source=s["limits_source"])


def _arr(v):
    return None if v is None else np.asarray(v, float)


def data_warnings(s: dict) -> list[str]:
    """What the data checks said of a session's records (labkit.calib.checks), the bias
    result's kind and its noise assumptions, and stored results that could not be read."""
    out = []
    cal, full = s.get("calibration") or {}, s.get("full_model") or {}
    seen = set()
    for c in list(cal.get("data_checks") or []) + list(full.get("checks") or []):
        line = f"record {c['label']!r} {c['verdict']}: " + "; ".join(c["reasons"])
        if c["verdict"] != "ok" and line not in seen:
            seen.add(line)
            out.append(line)
    test = (full.get("batch") or {}).get("record_test") or {}
    if test.get("flagged"):
        out.append(f"record residual test: {', '.join(test['flagged'])} inconsistent with the "
                   f"full model (p < {test['p_limit']:.2g})")
    session = s.get("_session")
    out += list(getattr(session, "result_problems", ()) or ())
    return out


def _warm_summary(s: dict) -> dict | None:
    """The stored warm-start result of a session beside its zero-start one (thesis figures
    4.3, 4.5, 4.7 in kind)."""
    warm, cold = s.get("_warm"), s.get("_result")
    if warm is None or cold is None:
        return None
    return {"source": (warm.warm_start or {}).get("source"),
            "same_record": bool((warm.warm_start or {}).get("same_record")),
            "convergence_time_s": warm.convergence_time_s,
            "convergence": warm.convergence,
            "zero_start_convergence_time_s": cold.convergence_time_s,
            "accel_bias_mps2": warm.accel_bias_mps2.tolist(),
            "gyro_drift_dps": warm.gyro_drift_dps.tolist(), "notes": list(warm.notes)}


# --- output --------------------------------------------------------------------------------
def _figures(sessions, analysis, plot_dir: pathlib.Path, workers: int,
             say=lambda _m: None) -> None:
    """Every figure as a job, rendered (in parallel when asked), file names attached."""
    jobs, where = [], []

    def add(target: dict, key: str, fn: str, name: str, **kwargs):
        jobs.append((fn, kwargs, str(plot_dir), name))
        where.append((target, key))

    for i, s in enumerate(sessions):
        base = f"{i + 1:02d}_{_slug(pathlib.Path(s['path']).stem)}"   # stable across re-runs
        s["plots"] = {}
        res = s.get("_result")
        if res is not None and getattr(res, "history", None):
            truth = {"gyro_drift_dps": s["sim_truth"]["gyro_drift_dps"]} if s["sim_truth"] else None
            add(s["plots"], "convergence", "convergence", base + "_convergence",
                history=res.history, title=f"{s['id']}: bias and drift estimates", truth=truth,
                convergence_time_s=s["calibration"].get("convergence_time_s"),
                record_sigma={"accel_bias_mps2": res.accel_bias_sigma_mps2.tolist(),
                              "gyro_drift_dps": res.gyro_drift_sigma_dps.tolist()})
        warm = s.get("_warm")
        if res is not None and warm is not None and res.history and warm.history:
            add(s["plots"], "warm_start", "warm_start", base + "_warm_start",
                zero=res.history, warm=warm.history,
                zero_time_s=res.convergence_time_s, warm_time_s=warm.convergence_time_s,
                title=f"{s['id']}: from zero and warm-started")
        t, temp = s["_temperature"]
        add(s["plots"], "temperature", "temperature", base + "_temperature", t_s=t, temp_c=temp,
            title="IMU temperature",
            segments=[g for g in s["segments"] if g["t_end_s"] is not None])
        add(s["plots"], "allan", "allan", base + "_allan", curves=s["_allan"],
            title=f"Allan deviation, {s['allan_record']}")
        if s.get("full_model_residuals"):
            add(s["plots"], "full_model", "full_model", base + "_full_model",
                residuals=s["full_model_residuals"],
                title=f"{s['id']}: record means before and after full-model compensation")
    for k, g in enumerate(analysis["groups"]):
        g["plots"] = {}
        if g["repeatability"]["accel_bias"]["n_mountings"] > 1:
            add(g["plots"], "repeatability", "repeatability", f"group{k + 1:02d}_repeatability",
                rep=g["repeatability"], title=g["label"])
    for k, cmp in enumerate(analysis["rate_comparison"]):
        cmp["plots"] = {}
        add(cmp["plots"], "rates", "rates", f"rates{k + 1:02d}", cmp=cmp,
            title=f"IMU SN {cmp['imu_serial']} / {cmp['test_type']}: rates compared")
    n = len(jobs)
    procs = min(workers, n) if workers > 1 and n >= 4 else 1
    say(f"drawing {n} figures (PNG and SVG) in {procs} process{'es' if procs > 1 else ''}")
    step = 1 if n <= 12 else math.ceil(n / 10)

    def done(k: int) -> None:
        if k % step == 0 or k == n:
            say(f"figures {k}/{n} drawn")

    for (target, key), files in zip(where, plots.render_all(jobs, workers, on_done=done)):
        target[key] = files


def _session_verdicts(sessions, analysis) -> None:
    """Per session: the group's verdict, whether its mounting is flagged, or why it is left
    out of the analysis."""
    by_id = {s["id"]: s for s in sessions}
    for s in sessions:
        s.update(group=None, outlier_reasons=[], repeatability=None)
    for x in analysis["excluded"]:
        by_id[x["session"]]["repeatability"] = "excluded"
    for g in analysis["groups"]:
        for s_id in g["sessions"]:
            s = by_id[s_id]
            s["group"] = g["label"]
            flags, verdicts = [], []
            for q, rep in g["repeatability"].items():
                verdicts.append(rep["verdict"])
                for m in rep["mountings"]:
                    if s_id in m["sessions"] and m["outlier"]:
                        flags += [f"{q.replace('_', ' ')}: {r}" for r in m["reasons"]]
            s["outlier_reasons"] = flags
            s["repeatability"] = ("single mounting" if "single mounting" in verdicts
                                  else "outlier" if flags
                                  else "fail" if "fail" in verdicts
                                  else "inconclusive" if "inconclusive" in verdicts else "pass")


def _split(sessions, estimates, opts) -> tuple[list, list]:
    """(estimates the analysis pools, the sessions left out with their reasons)."""
    by_id = {s["id"]: s for s in sessions}
    pooled, excluded = [], []
    for e in estimates:
        s = by_id[e.session]
        if s["complete"] or opts.include_incomplete:
            pooled.append(e)
            if not s["complete"]:
                s["included_although"] = s["record"]["reason"]
        else:
            excluded.append({"session": s["id"], "file": s["file"],
                             "mounting_id": s["mounting_id"], "reason": s["record"]["reason"]})
    for s in sessions:
        if s.get("calibration") is None and not s["complete"]:
            excluded.append({"session": s["id"], "file": s["file"],
                             "mounting_id": s["mounting_id"],
                             "reason": s["record"]["reason"] + "; not calibrated"})
    return pooled, excluded


CSV_HEAD = (["session", "file", "imu_serial", "mounting_id", "test_type", "nominal_rate_hz",
             "simulated", "status", "start_utc"]
            + [f"accel_bias_{a}_mps2" for a in AXES] + [f"accel_bias_sigma_{a}_mps2" for a in AXES]
            + [f"gyro_drift_{a}_dps" for a in AXES] + [f"gyro_drift_sigma_{a}_dps" for a in AXES]
            + [f"accel_bias_sigma_noise_{a}_mps2" for a in AXES]
            + [f"accel_bias_sigma_mounting_{a}_mps2" for a in AXES]
            + [f"gyro_drift_sigma_noise_{a}_dps" for a in AXES]
            + [f"gyro_drift_sigma_mounting_{a}_dps" for a in AXES]
            + [f"accel_bias_spread_predicted_{a}_mps2" for a in AXES]
            + [f"gyro_drift_spread_predicted_{a}_dps" for a in AXES]
            + ["convergence_time_s", "repeatability", "record_complete", "record_s",
               "planned_record_s", "good_packets", "bad_packets",
               "skipped_bytes", "actual_rate_hz", "dt_jitter_ms", "quality_ok",
               "calibration_error"])


def _csv_row(s: dict) -> list:
    c = s.get("calibration") or {}
    q = s["quality"]

    def vals(k, sub):
        return list((c.get(k) or {}).get(sub) or [None] * 3)

    def spread(k):
        return list(((s.get("spread") or {}).get(k) or {}).get("predicted") or [None] * 3)

    rec = s["record"]
    return ([s["id"], s["file"], s["imu_serial"], s["mounting_id"], s["test_type"],
             s["nominal_rate_hz"], s["simulated"], s["status"], s["start_utc"]]
            + vals("accel_bias", "value") + vals("accel_bias", "sigma")
            + vals("gyro_drift", "value") + vals("gyro_drift", "sigma")
            + vals("accel_bias", "sigma_noise") + vals("accel_bias", "sigma_mounting")
            + vals("gyro_drift", "sigma_noise") + vals("gyro_drift", "sigma_mounting")
            + spread("accel_bias") + spread("gyro_drift")
            + [c.get("convergence_time_s"), s.get("repeatability"), s["complete"],
               rec["recorded_s"], rec["planned_s"], q["good_packets"],
               q["bad_packets"], q["skipped_bytes"], q.get("actual_rate_hz"),
               q.get("dt_jitter_ms"), q["ok"], s.get("calibration_error")])


def _public(s: dict) -> dict:
    d = {k: v for k, v in s.items() if not k.startswith("_")}
    d["allan"] = {sensor: [cv.to_dict() for cv in s["_allan"][sensor]] for sensor in ("gyro", "accel")}
    d["allan"]["rate_hz"] = s["_allan"]["rate_hz"]
    return d


def build_report(session_paths, out_dir, *, options: ReportOptions | None = None) -> str:
    """Write the report of the given sessions into out_dir; returns the index.html path."""
    from labkit.report.html import render_index

    opts = options or ReportOptions()
    paths = resolve_sessions(session_paths)
    out = pathlib.Path(out_dir)
    plot_dir = out / "plots"
    try:
        plot_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LabkitError(f"{out}: cannot create the report folder: {e.strerror}") from e
    say = _Say(opts.progress)
    if len(paths) > 1:      # (one session: its line once read, or its error line alone)
        say(f"{len(paths)} sessions to read")
    sessions = []
    for i, p in enumerate(paths):
        sessions.append(_load_session(p, opts))
        s = sessions[-1]
        say(f"[{i + 1}/{len(paths)}] {s['file']}: {s['quality']['n_samples']} IMU samples, "
            f"Allan deviation over {s['allan_record']}")
        for problem in s["_session"].result_problems:
            say(f"warning: {problem}")
    ids = [s["id"] for s in sessions]
    for s in sessions:                       # two copies of one run under different names
        if ids.count(s["id"]) > 1:
            s["id"] = f"{s['id']} ({s['file']})"
    _results(sessions, opts)
    _full_models(sessions, opts, say)
    for s in sessions:
        res = s["_result"]
        s["calibration"] = res.to_json_dict(session_path=s["path"]) if res is not None else None
        s["data_warnings"] = data_warnings(s)
        s["integration"] = None
        # (a result of the full model's biases, n_states 0, has no filter to integrate with)
        if res is not None and res.n_states and opts.integration and s["test_type"] == "static":
            if _too_long_to_integrate(s["_session"]):
                from labkit.calib.run import FREE_INTEGRATION_MAX_S
                s["integration_error"] = (
                    f"not computed for a record of {s['quality'].get('duration_s', 0) / 3600:.1f}"
                    f" h: free integration is compared over records of up to "
                    f"{FREE_INTEGRATION_MAX_S / 3600:.0f} h (the unaided vertical channel "
                    "diverges exponentially, the horizontal error grows past any meaning)")
                continue
            say(f"{s['file']}: free integration against the filter (thesis table 4.5 cases)")
            try:
                s["integration"] = _integration_rows(s["_session"], res)
            except LabkitError as e:
                s["integration_error"] = str(e)
    for s in sessions:
        s["warm_start"] = _warm_summary(s)
    estimates = [e for e in (_estimate(s) for s in sessions) if e is not None]
    pooled, excluded = _split(sessions, estimates, opts)
    analysis = analyse(pooled, opts.limits)
    analysis["excluded"] = excluded
    analysis["include_incomplete"] = opts.include_incomplete
    analysis["min_record_fraction"] = opts.min_record_fraction
    _session_verdicts(sessions, analysis)
    from labkit.report.fullmodel import full_model_section
    analysis["full_model"] = full_model_section(sessions)
    _figures(sessions, analysis, plot_dir, opts.workers, say)
    doc = to_jsonable({
        "labkit_version": labkit.__version__,
        "generated_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "any_simulated": any(s["simulated"] for s in sessions),
        "sessions": [_public(s) for s in sessions], **analysis})
    (out / "summary.json").write_text(json.dumps(doc, indent=1) + "\n",
                                      encoding="utf-8")
    with open(out / "summary.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_HEAD)
        w.writerows(_csv_row(s) for s in sessions)
    index = out / "index.html"
    index.write_text(render_index(doc, plot_prefix="plots/"), encoding="utf-8")
    say(f"wrote summary.json, summary.csv and index.html into {out}")
    return str(index)
