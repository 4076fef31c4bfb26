"""Sessions in, calibration results out. A session is opened once (labkit.session.store); calib
works on the Session it returns and never opens files itself. `store_result` appends a result
to the session file (`labkit calibrate --store`, and `labkit run` at the end of its run)."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from datetime import datetime, timezone

import numpy as np

from labkit.calib.data import CalibInput, calib_input
from labkit.calib.filter import FilterConfig, calibrate, compare_integration
from labkit.calib.result import CalibResult
from labkit.core.errors import LabkitError, SessionError
from labkit.core.jsonconv import to_jsonable

NAME_PREFIX = "spkf"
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


def session_input(session, config: FilterConfig | None = None) -> CalibInput:
    from labkit.session.store import LazyImu

    if isinstance(session.imu, LazyImu):
        from labkit.calib.stream import streamed_input
        data = streamed_input(session, config or config_for_session(session))
    else:
        data = calib_input(session)
    if not data.segments:
        raise SessionError(f"{session.path}: no record segment to calibrate (status {session.status})")
    if len(data.t_s) < 10:
        raise SessionError(f"{session.path}: only {len(data.t_s)} IMU samples; nothing to calibrate")
    data.meta = {**(data.meta or {}), "session_status": session.status}
    return data


def config_for_session(session, base: FilterConfig | None = None) -> FilterConfig:
    """The filter configuration that matches how the session's samples were taken.

    A polled unit answers each poll with one instantaneous sample of its native-rate stream,
    not an average since the last poll: every sample carries the native stream's noise, so the
    white-noise density the filter must assume grows by sqrt(native rate / poll rate). (This is
    why 20 Hz polled data calibrates worse than the 133 Hz stream.)"""
    base = base or FilterConfig()
    if base.static_average_s is None and is_long(session) and _all_static(session):
        base = replace(base, static_average_s=STATIC_AVERAGE_S)
    native_hz = session.native_rate_hz
    rate_hz = float(session.meta.get("nominal_rate_hz") or native_hz)
    if session.stream_mode != "polled" or rate_hz >= native_hz:
        return base
    k = math.sqrt(native_hz / rate_hz)
    return replace(base, arw_dps_rthz=base.arw_dps_rthz * k, vrw_mps_rthz=base.vrw_mps_rthz * k)


def _all_static(session) -> bool:
    segs = [g for g in session.segments if g.kind in ("static", "rate")]
    return bool(segs) and all(not any(g.rate_dps) for g in segs)


def _stored_name(res: CalibResult) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    return f"{NAME_PREFIX}{res.n_states}_{stamp}"


def store_result(path, res: CalibResult, name: str | None = None) -> str:
    from labkit.session.store import SessionStore

    name = name or _stored_name(res)
    arrays = {f"history_{k}": np.asarray(v) for k, v in res.history.items()}
    arrays["accel_bias_mps2"] = res.accel_bias_mps2
    arrays["accel_bias_sigma_mps2"] = res.accel_bias_sigma_mps2
    arrays["gyro_drift_dps"] = res.gyro_drift_dps
    arrays["gyro_drift_sigma_dps"] = res.gyro_drift_sigma_dps
    SessionStore.add_result(path, name, arrays, {"result": res.to_json_dict(str(path))})
    return name


def stored_result(session, n_states: int = 15) -> CalibResult | None:
    """The newest stored result of this filter size, with its history; None if there is none."""
    found = session.result(f"{NAME_PREFIX}{n_states}_")
    if found is None:
        return None
    d = dict(found.attrs["result"])
    d["history"] = {k[len("history_"):]: v for k, v in found.arrays.items()
                    if k.startswith("history_")}
    return CalibResult.from_json_dict(d)


def calibrate_loaded(session, config: FilterConfig | None = None, progress=None,
                     reuse: bool = True) -> CalibResult:
    """Calibrate an opened session; a stored result of the same filter configuration is reused,
    so calibrating twice gives the same numbers."""
    if config is None:
        config = config_for_session(session)
    if reuse:
        found = stored_result(session, config.n_states)
        if found is not None and _same_config(found.config, config.to_dict()):
            return found
    data = session_input(session, config)
    if progress:
        progress(f"calibrating {session.path.name}: {len(data.t_s)} samples, "
                 f"{len(data.segments)} segment(s)")
    try:
        return calibrate(data, config)
    except SessionError:
        raise
    except LabkitError as e:   # the filter names the sample; say which file it came from
        raise SessionError(f"{session.path}: {e}") from e


def calibrate_session(path, store: bool = False, config: FilterConfig | None = None,
                      progress=None, reuse: bool = True) -> CalibResult:
    """Open a session once, calibrate it, optionally append the result to it. A long record
    is streamed from the file instead of being read whole."""
    session = open_for_calibration(path)
    res = calibrate_loaded(session, config, progress, reuse)
    if store and not _is_stored(session, res):
        store_result(path, res)
    return res


def open_for_calibration(path):
    """The Session, its IMU samples in memory; a long record's left in the file (LazyImu)."""
    from labkit.session.store import SessionStore

    session = SessionStore.open(path, lazy_imu=True)
    return session if is_long(session) else SessionStore.open(path)


def calibrate_file(path) -> CalibResult:
    """A fleet job (labkit.core.fleet): the CalibResult, history included, of one session file,
    which is only read."""
    import os

    return calibrate_session(os.path.abspath(path))


def _is_stored(session, res: CalibResult) -> bool:
    found = stored_result(session, res.n_states)
    return found is not None and _same_config(found.config, res.config) and \
        np.array_equal(found.accel_bias_mps2, res.accel_bias_mps2)


def _same_config(stored: dict, current: dict) -> bool:
    """A stored config went through JSON; compare the current one in the same form."""
    return json.dumps(to_jsonable(stored), sort_keys=True) == json.dumps(to_jsonable(current),
                                                                         sort_keys=True)


def compare_integration_session(path) -> list[dict]:
    from labkit.session.store import SessionStore

    session = SessionStore.open(path, lazy_imu=True)
    span_s = len(session.imu) / session.nominal_rate_hz
    if is_long(session) or span_s > FREE_INTEGRATION_MAX_S:
        raise SessionError(f"{path}: a record of {span_s / 3600:.1f} h; the free-integration "
                           f"comparison is for records up to {FREE_INTEGRATION_MAX_S / 3600:.0f} h "
                           "(the unaided vertical channel diverges exponentially)")
    session = SessionStore.open(path)
    data = session_input(session)
    kinds = {s.kind for s in data.segments}
    if kinds != {"static"}:
        raise SessionError(f"{path}: the free-integration comparison needs a static session "
                           f"(segments here: {', '.join(sorted(kinds))})")
    res = calibrate(data, config_for_session(session))
    return compare_integration(data, res)


def format_comparison(path, rows: list[dict]) -> str:
    from labkit.calib.result import comparison_table

    return f"{path}: free integration versus filter (thesis table 4.5 cases)\n" + comparison_table(rows)
