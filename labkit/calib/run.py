"""Opened sessions in, calibration results out. calib works on the Session that
labkit.session.store returns and never opens a file itself: opening, warm starts from a file and
storing a result (`labkit calibrate --store`) are labkit.flows.calibrate's; `result_arrays` is
what a stored result holds.

Stored results are named `spkf<n>_<UTC stamp>` (from zero) and `spkf<n>w_<UTC stamp>` (warm
started); the newest of a kind is the session's result of that kind."""
from __future__ import annotations

import json
import pathlib
from dataclasses import replace
from datetime import datetime, timezone

import numpy as np

from labkit.calib.checks import check_records, summary_lines, without_refused
from labkit.calib.data import CalibInput, calib_input, procedure_mounting
from labkit.calib.noise import NoiseAssumptions, NoiseRequest, polled_factor
from labkit.calib.noise import assumptions as noise_assumptions
from labkit.calib.filter import FilterConfig, calibrate, compare_integration
from labkit.calib.result import CalibResult
from labkit.core.errors import CalibrationError, LabkitError, SessionError
from labkit.core.jsonconv import to_jsonable

NAME_PREFIX = "spkf"
WARM_MARK = "w"
# A session with more IMU samples than this is a long record (4.4 h at 133 Hz, some 170 MB as
# arrays): it is streamed from the file, and its static segments are reduced to averaged
# increments over STATIC_AVERAGE_S (labkit.calib.reduce) unless the configuration says otherwise.
LONG_RECORD_SAMPLES = 1 << 21
STATIC_AVERAGE_S = 0.25
# Free integration is compared over records up to this long: past it the unaided vertical
# channel has diverged exponentially and the horizontal error is past any meaning.
FREE_INTEGRATION_MAX_S = 4 * 3600.0


def is_long(session) -> bool:
    return len(session.imu) > LONG_RECORD_SAMPLES


def not_for_the_table(session) -> str | None:
    """Why a session is not one to calibrate (a field run: no table), else None."""
    if (session.meta.get("metadata") or {}).get("table") != "none":
        return None
    return ("a field session (table: none): its records were not taken on a table, so there is "
            f"nothing to calibrate; `labkit navigate {session.path.name}` navigates it (with "
            "--calibration, a table session's result)")


def session_input(session, config: FilterConfig | None = None) -> CalibInput:
    why = not_for_the_table(session)
    if why:
        raise SessionError(f"{session.path}: {why}")

    if hasattr(session.imu, "blocks"):        # a LazyImu: the samples stay in the file
        from labkit.calib.stream import streamed_input
        data = streamed_input(session, config or config_for_session(session))
    else:
        data = calib_input(session)
    if not data.segments:
        raise CalibrationError(f"{session.path}: no record segment to calibrate (status "
                               f"{session.status})")
    if len(data.t_s) < 10:
        raise CalibrationError(f"{session.path}: only {len(data.t_s)} IMU samples; nothing to "
                               "calibrate")
    data.meta = {**(data.meta or {}), "session_status": session.status}
    return data


def mounting_for_session(session, tilt_sigma_deg: float | None = None,
                         heading_sigma_deg: float | None = None,
                         base: FilterConfig | None = None) -> tuple[float, float, str]:
    """(tilt, heading, source) of the mounting uncertainty a session's calibration assumes.

    Each value comes from the first that gives it: the argument (`--tilt-sigma`,
    `--heading-sigma`), the procedure's `mounting:` block, the station's `mounting.*_sigma_deg`
    (the session's snapshot), else `base` (labkit's default)."""
    base = base or FilterConfig()
    proc = procedure_mounting(session)
    station = getattr(session.station, "mounting", None)
    out, sources = [], []
    for key, given in (("tilt_sigma_deg", tilt_sigma_deg),
                       ("heading_sigma_deg", heading_sigma_deg)):
        if given is not None:
            value, where = float(given), "command line"
        elif key in proc:
            value, where = proc[key], "procedure"
        elif station is not None:
            value, where = float(getattr(station, key)), "station"
        else:
            value, where = float(getattr(base, key)), base.mounting_source
        out.append(value)
        sources.append(where)
    source = sources[0] if sources[0] == sources[1] else \
        f"tilt from {sources[0]}, heading from {sources[1]}"
    return out[0], out[1], source


def config_for_session(session, base: FilterConfig | None = None,
                       tilt_sigma_deg: float | None = None,
                       heading_sigma_deg: float | None = None,
                       noise: NoiseAssumptions | None = None) -> FilterConfig:
    """The filter configuration that matches how the session's samples were taken.

    The white noise is the noise model's (labkit.calib.noise; default: the station's figures
    for the unit, the data sheet's unless the lab gave better; a measured model is applied by
    calibrate_loaded, which has the data). A polled unit answers each poll with one
    instantaneous sample of its native-rate stream, not an average since the last poll: every
    sample carries the native stream's noise, so the white-noise density the filter must
    assume grows by sqrt(native rate / poll rate). (This is why 20 Hz polled data calibrates
    worse than the 133 Hz stream.) The mounting uncertainty comes from mounting_for_session."""
    base = base or FilterConfig()
    tilt, heading, source = mounting_for_session(session, tilt_sigma_deg, heading_sigma_deg, base)
    base = replace(base, tilt_sigma_deg=tilt, heading_sigma_deg=heading, mounting_source=source)
    if base.static_average_s is None and is_long(session) and _all_static(session):
        base = replace(base, static_average_s=STATIC_AVERAGE_S)
    if noise is not None and noise.model != "measured":
        base = replace(base, arw_dps_rthz=noise.arw_deg_rthr / 60.0,
                       vrw_mps_rthz=noise.vrw_mps_rthr / 60.0)
    k = polled_factor(session)
    if k == 1.0:
        return base
    return replace(base, arw_dps_rthz=base.arw_dps_rthz * k, vrw_mps_rthz=base.vrw_mps_rthz * k)


def measured_config(config: FilterConfig, checks) -> FilterConfig:
    """The white noise measured in the records (the checks' densities, pooled in power over
    the records and the axes of each triad) in place of the figures."""
    d = np.array([c.measured for c in checks if c.measured is not None])
    if not d.size or not np.all(np.isfinite(d)):
        return config
    vrw = float(np.sqrt(np.mean(d[:, :3] ** 2)))
    arw = float(np.degrees(np.sqrt(np.mean(d[:, 3:] ** 2))))
    return replace(config, vrw_mps_rthz=vrw, arw_dps_rthz=arw)


def _prefix(n_states: int, warm: bool) -> str:
    return f"{NAME_PREFIX}{n_states}{WARM_MARK if warm else ''}_"


def _all_static(session) -> bool:
    segs = [g for g in session.segments if g.kind in ("static", "rate")]
    return bool(segs) and all(not any(g.rate_dps) for g in segs)


def stored_name(res: CalibResult) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    return _prefix(res.n_states, bool(res.warm_start)) + stamp


def result_arrays(res: CalibResult) -> dict:
    """The arrays a stored result holds (its history and its biases)."""
    arrays = {f"history_{k}": np.asarray(v) for k, v in res.history.items()}
    arrays["accel_bias_mps2"] = res.accel_bias_mps2
    arrays["accel_bias_sigma_mps2"] = res.accel_bias_sigma_mps2
    arrays["gyro_drift_dps"] = res.gyro_drift_dps
    arrays["gyro_drift_sigma_dps"] = res.gyro_drift_sigma_dps
    return arrays


def result_entry(path, res: CalibResult) -> tuple:
    """(name, arrays, attrs) of a new bias result, as SessionStore.add_result takes them."""
    return stored_name(res), result_arrays(res), {"result": res.to_json_dict(str(path))}


def stored(write) -> None:
    """Run a write of a result into its session: a session it cannot be written into makes
    the calibration fail (CalibrationError), naming the session and why."""
    try:
        write()
    except CalibrationError:
        raise
    except SessionError as e:
        err = CalibrationError(f"{e} (the calibration was not stored)")
        err.hdf5_write_failed = getattr(e, "hdf5_write_failed", False)  # type: ignore[attr-defined]
        raise err from e


def stored_result(session, n_states: int = 15, warm: bool = False) -> CalibResult | None:
    """The newest stored result of this filter size (from zero, or warm-started), with its
    history; None if there is none."""
    found = session.result(_prefix(n_states, warm))
    if found is None:
        return None
    d = dict(found.attrs["result"])
    d["history"] = {k[len("history_"):]: v for k, v in found.arrays.items()
                    if k.startswith("history_")}
    return CalibResult.from_json_dict(d)


def calibrate_loaded(session, config: FilterConfig | None = None, progress=None,
                     reuse: bool = True, warm_from: CalibResult | None = None,
                     warm_source: str | None = None, warm_sigma_scale: float = 1.0,
                     noise: NoiseRequest | None = None,
                     data: CalibInput | None = None) -> CalibResult:
    """Calibrate an opened session (`data`: its input, when already built: session_input); a
    stored result of the same filter configuration is reused,
    so calibrating twice gives the same numbers. With `warm_from`, the filter starts from that
    result's estimate with its sigma x warm_sigma_scale as the prior (thesis section 4.2).
    Every record is checked first (labkit.calib.checks): a refused one is left out, a warning
    noted; the noise model (default: the station's figures) is kept in the result."""
    na = noise_assumptions(session, noise, "station")
    if config is None:
        config = config_for_session(session, noise=na)
    if warm_from is not None:
        config = FilterConfig.warm_start(warm_from, warm_sigma_scale, base=config)
    raw, data, checks = data, None, []
    if na.model == "measured":
        data, checks = _checked_input(session, config, na, raw)
        config = measured_config(config, checks)
    if reuse:
        found = stored_result(session, config.n_states, warm=warm_from is not None)
        if found is not None and same_config(found.config, config.to_dict()) \
                and found.noise == to_jsonable(na.to_dict()):
            return found
    if data is None:
        data, checks = _checked_input(session, config, na, raw)
    if progress:
        progress(f"calibrating {session.path.name}: {len(data.t_s)} samples, "
                 f"{len(data.segments)} segment(s)")
    try:
        res = calibrate(data, config)
    except SessionError:
        raise
    except LabkitError as e:   # the filter names the sample; say which file it came from
        raise CalibrationError(f"{session.path}: {e}") from e
    res.noise = to_jsonable(na.to_dict())
    res.data_checks = [c.to_dict() for c in checks]
    res.timing = record_timing(session, [g.label for g in data.segments])
    _apply_unit_model(session, res, data)
    res.notes += summary_lines(checks)
    if warm_from is not None:
        res.warm_start = _warm_record(session, warm_from, warm_source, warm_sigma_scale)
        if res.warm_start["same_record"]:
            res.notes.append("warm-started from this same record: the prior and the data are "
                             "the same information counted twice, so this sigma is too small "
                             "by about sqrt(2); it shows how fast the filter settles from a "
                             "good start (thesis figures 4.3, 4.5, 4.7), the zero-start result "
                             "is the calibration")
    return res


def _apply_unit_model(session, res: CalibResult, data: CalibInput) -> None:
    """A station that names a full model for this unit: the apparent bias with the model
    taken off, beside it (labkit.calib.unit_model.model_applied)."""
    from labkit.calib.unit_model import model_applied, unit_model

    st = getattr(session, "station", None)
    if st is None or res.n_states != 15:
        return
    try:
        ref = unit_model(st, session.imu_serial)
    except (LabkitError, OSError) as e:
        res.notes.append(f"the station names a full model for this unit that cannot be read "
                         f"({e}); the bias stays apparent")
        return
    if ref is not None:
        res.model_applied = to_jsonable(model_applied(res, data, ref))


def record_timing(session, labels) -> dict:
    """How the sample times of the records used were obtained (Session.record_times), and the
    unit's clock model."""
    wanted = set(labels)
    cm = dict(session.clock_model or {})
    return to_jsonable({"records": [r for r in session.record_times() if r["label"] in wanted],
                        "clock_model": {k: cm.get(k) for k in (
                            "applied_to_t_s", "refused", "tick_s", "uncertainty_s",
                            "latency_median_s", "latency_p95_s", "basis") if k in cm},
                        "unit": "s"})


def _checked_input(session, config: FilterConfig, noise: NoiseAssumptions,
                   data: CalibInput | None = None):
    """The filter's input (`data`, else built here) with its records checked
    (labkit.calib.checks), refused ones out. A long record reduced to averaged increments is
    not checked sample by sample."""
    if data is None:
        data = session_input(session, config)
    if data.hold is not None:
        return data, []
    checks = check_records(data, noise, session.telemetry,
                           getattr(session.station, "mounting", None))
    kept = without_refused(data, checks)
    if not kept.segments:
        raise CalibrationError(f"{session.path}: every record refused by the data checks: "
                           + "; ".join(summary_lines(checks)))
    return kept, checks


def _warm_record(session, previous: CalibResult, source, scale) -> dict:
    same = False
    if source:
        try:
            same = pathlib.Path(source).resolve() == pathlib.Path(session.path).resolve()
        except OSError:
            pass
    return {"source": str(source or "a previous result"),
            "sigma_scale": float(scale), "same_record": bool(same),
            "initial_accel_bias_mps2": [float(v) for v in previous.accel_bias_mps2],
            "initial_gyro_drift_dps": [float(v) for v in previous.gyro_drift_dps],
            "prior_accel_sigma_mps2": [float(v) * scale for v in previous.accel_bias_sigma_mps2],
            "prior_gyro_sigma_dps": [float(v) * scale for v in previous.gyro_drift_sigma_dps]}


def warm_start_result(doc, path) -> CalibResult:
    """The result a warm start begins from, out of a JSON document as `labkit calibrate --json`
    prints it (read by labkit.flows.calibrate.load_warm_start)."""
    if not isinstance(doc, dict):
        raise SessionError(f"{path}: expected one result object (labkit calibrate --json of one "
                           "session)")
    try:
        res = CalibResult.from_json_dict(doc)
    except (KeyError, TypeError, ValueError) as e:
        raise SessionError(f"{path}: not a labkit calibration result: missing or bad {e}") \
            from None
    if res.n_states != 15:
        raise SessionError(f"{path}: a warm start needs a 15-state result (biases estimated)")
    return res


def calibrate_configured(session, config: FilterConfig | None = None, progress=None,
                         reuse: bool = True, tilt_sigma_deg: float | None = None,
                         heading_sigma_deg: float | None = None,
                         warm_from: CalibResult | None = None, warm_source: str | None = None,
                         warm_sigma_scale: float = 1.0, noise: NoiseRequest | None = None,
                         data: CalibInput | None = None) -> CalibResult:
    """calibrate_loaded with the configuration the session calls for (config_for_session, the
    mounting sigmas given) unless `config` is given; `data`: its input, already built."""
    if config is None:
        config = config_for_session(session, tilt_sigma_deg=tilt_sigma_deg,
                                    heading_sigma_deg=heading_sigma_deg,
                                    noise=noise_assumptions(session, noise, "station"))
    return calibrate_loaded(session, config, progress, reuse, warm_from, warm_source,
                            warm_sigma_scale, noise, data)


def is_stored(session, res: CalibResult) -> bool:
    """Whether the session holds this result already (same configuration and biases)."""
    found = stored_result(session, res.n_states, warm=bool(res.warm_start))
    return found is not None and same_config(found.config, res.config) and \
        np.array_equal(found.accel_bias_mps2, res.accel_bias_mps2)


def same_config(stored: dict, current: dict) -> bool:
    """A stored config went through JSON; compare the current one in the same form."""
    return json.dumps(to_jsonable(stored), sort_keys=True) == json.dumps(to_jsonable(current),
                                                                         sort_keys=True)


def compare_integration_loaded(session) -> list[dict]:
    """The free-integration comparison of an opened static session (its samples in memory)."""
    data = session_input(session)
    kinds = {s.kind for s in data.segments}
    if kinds != {"static"}:
        raise SessionError(f"{session.path}: the free-integration comparison needs a static "
                           f"session (segments here: {', '.join(sorted(kinds))})")
    res = calibrate(data, config_for_session(session))
    return compare_integration(data, res)


def too_long_to_integrate(session) -> str | None:
    """Why a session's record is too long for the free-integration comparison, else None."""
    span_s = len(session.imu) / session.nominal_rate_hz
    if is_long(session) or span_s > FREE_INTEGRATION_MAX_S:
        return (f"{session.path}: a record of {span_s / 3600:.1f} h; the free-integration "
                f"comparison is for records up to {FREE_INTEGRATION_MAX_S / 3600:.0f} h "
                "(the unaided vertical channel diverges exponentially)")
    return None


def format_comparison(path, rows: list[dict]) -> str:
    from labkit.calib.result import comparison_table

    return f"{path}: free integration versus filter (thesis table 4.5 cases)\n" + comparison_table(rows)
