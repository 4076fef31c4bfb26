"""The full error model of a session: when it applies, both estimators, their agreement, and the
per-segment residuals before and after compensation (what `labkit calibrate` adds to its result).

The rule (`--model`): `bias` never fits it; `full` always tries; `auto` fits it when the session's
records hold at least two distinct table states (orientation, outer rate) and the design of the
groups they can show is well conditioned (design_condition below AUTO_CONDITION_MAX). The groups:
every group when a record turns the outer axis at MIN_RATE_DPS or more, else the static ones
(the Earth rate alone cannot show a gyro scale factor or misalignment).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np

from labkit.calib import batch, fullmodel as fm, fullmodel_filter
from labkit.calib.checks import check_records, summary_lines, without_refused
from labkit.calib.data import CalibInput
from labkit.calib.noise import NoiseAssumptions, NoiseRequest
from labkit.calib.noise import assumptions as noise_assumptions
from labkit.calib.fullmodel_result import FullModel
from labkit.core.errors import CalibrationError, LabkitError
from labkit.core.jsonconv import to_jsonable

MODES = ("auto", "bias", "full")
# The shipped designs score 2 to 13 (six_position, multi_position static; rate_transfer and
# full_cal with every group); a design that cannot tell two parameters apart scores above 1e12.
AUTO_CONDITION_MAX = 1e4
# An outer rate this large shows the gyro scale factors (10 deg/s is 700 x the Earth rate).
MIN_RATE_DPS = 1.0
STORE_PREFIX = "fullmodel_"


@dataclass(frozen=True)
class Design:
    """The table states a session's records hold, and how well they separate the parameters."""

    angles_deg: np.ndarray        # (n, 3) outer, middle, inner at each record's start
    rates_dps: np.ndarray         # (n,) outer-axis rate
    durations_s: np.ndarray       # (n,)
    n_states: int                 # distinct (orientation, rate) among the records
    groups: tuple
    condition: float


@dataclass(frozen=True)
class Decision:
    applies: bool
    reason: str
    design: Design | None = None


@dataclass
class FullModelRun:
    """Both estimators on one session, with the residuals of the batch estimate per record."""

    batch: FullModel
    filter: FullModel | None
    filter_error: str | None
    design: Design
    labels: list
    residual_before: np.ndarray   # (n, 6) record mean - nominal model (accel m/s^2, gyro deg/s)
    residual_after: np.ndarray    # (n, 6) record mean - batch model
    noise: NoiseAssumptions | None = None
    checks: list = field(default_factory=list)    # RecordCheck per record, refused ones too

    def agreement(self) -> dict:
        """(batch - filter) / hypot(sigma_b, sigma_f) per estimated parameter. Both see the same
        data, so this denominator is the larger of the plausible ones: |z| > 3 is a real
        disagreement, a small |z| is expected."""
        if self.filter is None:
            return {"available": False, "reason": self.filter_error}
        idx = self.batch.estimated
        sb, sf = self.batch.sigmas()[idx], self.filter.sigmas()[idx]
        z = (self.batch.params - self.filter.params)[idx] / np.hypot(sb, sf)
        return {"available": True, "names": [fm.NAMES[i] for i in idx], "z": z,
                "max_abs_z": float(np.max(np.abs(z))), "rms_z": float(np.sqrt(np.mean(z ** 2)))}

    def to_json_dict(self, rule: str) -> dict:
        d = self.design
        gyro = slice(3, 6)
        before, after = self.residual_before.copy(), self.residual_after.copy()
        before[:, gyro], after[:, gyro] = np.rad2deg(before[:, gyro]), np.rad2deg(after[:, gyro])
        return to_jsonable({
            "rule": rule, "groups": list(d.groups), "condition": d.condition,
            "n_states": d.n_states,
            "noise": self.noise.to_dict() if self.noise is not None else None,
            "checks": [c.to_dict() for c in self.checks],
            "refused_records": [c.label for c in self.checks if c.verdict == "refused"],
            "sigma": "every +- and sigma is 1 sigma",
            "batch": self.batch.to_json_dict(), "filter": (self.filter.to_json_dict()
                                                            if self.filter is not None else None),
            "filter_error": self.filter_error, "agreement": self.agreement(),
            "records": {"labels": list(self.labels), "angles_deg": d.angles_deg,
                        "outer_rate_dps": d.rates_dps, "duration_s": d.durations_s,
                        "units": {"accel": "m/s^2", "gyro": "deg/s"},
                        "residual_before": before, "residual_after": after}})


def _mounting(session):
    return getattr(getattr(session, "station", None), "mounting", None)


def design_of(angles_deg, rates_dps, durations_s, site=None, mounting=None) -> Design:
    """The Design of records at table angles (outer, middle, inner), outer rates, durations."""
    ang = np.asarray(angles_deg, float).reshape(-1, 3)
    rates = np.asarray(rates_dps, float).reshape(-1)
    dur = np.asarray(durations_s, float).reshape(-1)
    states = {(tuple(np.round(a, 3)), round(float(r), 3)) for a, r in zip(ang, rates)}
    groups = fm.FULL_GROUPS if np.any(np.abs(rates) >= MIN_RATE_DPS) else fm.STATIC_GROUPS
    cond = (fm.design_condition(ang, rates, groups, np.maximum(dur, 1.0), site, mounting)
            if len(states) >= 2 else math.inf)
    return Design(ang, rates, dur, len(states), tuple(groups), cond)


def session_design(data: CalibInput, mounting=None) -> Design:
    segs = sorted(data.segments, key=lambda s: s.t_start_s)
    # CalibInput segments carry (roll, pitch, yaw) = (inner, middle, outer)
    ang = [[s.attitude_deg[2], s.attitude_deg[1], s.attitude_deg[0]] for s in segs]
    rates = [s.yaw_rate_dps if s.kind == "rate" else 0.0 for s in segs]
    dur = [s.t_end_s - s.t_start_s for s in segs]
    return design_of(ang, rates, dur, data.site, mounting)


def design_note(design: Design) -> str | None:
    """One line about a plan's design (`labkit check`), None for fewer than two table states."""
    if design.n_states < 2:
        return None
    verdict = ("labkit calibrate fits the full model" if design.condition < AUTO_CONDITION_MAX
               else f"ill conditioned (>= {AUTO_CONDITION_MAX:g}): labkit calibrate fits the "
                    "biases alone unless --model full")
    kind = "every group" if design.groups == tuple(fm.FULL_GROUPS) else "the static groups"
    return (f"full model design: {len(design.rates_dps)} records in {design.n_states} table "
            f"states, {kind} ({sum(fm.GROUPS[g][0] for g in design.groups)} parameters), "
            f"condition number {design.condition:.3g}; {verdict}")


def decide(data: CalibInput, mode: str = "auto", mounting=None) -> Decision:
    if mode not in MODES:
        raise LabkitError(f"--model {mode!r}: choose one of {', '.join(MODES)}")
    if mode == "bias":
        return Decision(False, "--model bias")
    design = session_design(data, mounting)
    if design.n_states < 2:
        return Decision(False, f"the records hold one table state ({len(data.segments)} "
                               "record(s) at one orientation and rate): the full model needs "
                               "several", design)
    if mode == "full":
        return Decision(True, "--model full", design)
    if not design.condition < AUTO_CONDITION_MAX:
        return Decision(False, f"the design of {len(design.groups)} groups is ill conditioned "
                               f"(condition {design.condition:.3g} >= {AUTO_CONDITION_MAX:g})",
                        design)
    return Decision(True, f"auto: {design.n_states} table states, condition "
                          f"{design.condition:.3g} < {AUTO_CONDITION_MAX:g}", design)


def fit_full(data: CalibInput, design: Design, mounting=None, with_filter: bool = True,
             noise: NoiseAssumptions | None = None, telemetry=None) -> FullModelRun:
    """Both estimators on the records that pass their checks (labkit.calib.checks); the noise
    (labkit.calib.noise) sets the white-noise PSD (measured, or the figures) and the bias
    instability the batch and the filter assume."""
    noise = noise or default_noise()
    checks = check_records(data, noise, telemetry, mounting)
    used = without_refused(data, checks)
    if len(used.segments) < len(data.segments):
        design = session_design(used, mounting)
        refused = [c.label for c in checks if c.verdict == "refused"]
        if design.n_states < 2 or not design.condition < AUTO_CONDITION_MAX:
            raise fm.FullModelError(
                f"{len(refused)} of {len(data.segments)} records refused by the data checks "
                f"({', '.join(refused[:6])}{', ...' if len(refused) > 6 else ''}); the rest "
                f"cannot give the model (condition {design.condition:.3g}): "
                + "; ".join(summary_lines(checks)[:3]))
    cfg = noise.noise_config()
    b = batch.fit(used, design.groups, cfg, mounting, psd=noise.white_psd_si())
    f, ferr = None, None
    if with_filter:
        try:
            f = fullmodel_filter.fit(used, design.groups, cfg, mounting, psd=b.white_psd)
        except LabkitError as e:
            ferr = str(e)
    mom = fm.interval_moments(used, None, mounting)
    y = fm.interval_means(used, mom)
    before = y - fm.predict(np.zeros(fm.N_PARAMS), mom)
    after = y - fm.predict(b.params, mom)
    return FullModelRun(b, f, ferr, design, list(mom.labels), before, after, noise, checks)


def default_noise() -> NoiseAssumptions:
    """The full model's assumptions for an input with no session: measured white noise, the
    units entry's defaults for the bias instability."""
    from types import SimpleNamespace

    stub = SimpleNamespace(station=None, imu_serial=None, native_rate_hz=133.0, meta={},
                           stream_mode="continuous")
    return noise_assumptions(stub, None, "measured")


def full_model_of_session(session, data: CalibInput, mode: str = "auto",
                          with_filter: bool = True, noise: NoiseRequest | None = None,
                          progress=None) -> tuple[Decision, FullModelRun | None]:
    """The decision and, when it applies, the fit (progress(line) is told before it starts).
    Errors name the session."""
    mounting = _mounting(session)
    dec = decide(data, mode, mounting)
    if not dec.applies:
        return dec, None
    if progress is not None:
        progress(f"fitting the full model ({dec.reason})")
    try:
        return dec, fit_full(data, dec.design, mounting, with_filter,
                             noise_assumptions(session, noise, "measured"), session.telemetry)
    except LabkitError as e:
        raise CalibrationError(f"{session.path}: full model: {e}") from e


def full_model_arrays(doc: dict) -> dict:
    """The arrays a stored full-model document holds beside it."""
    return {"params_si": np.asarray(_params_si(doc["batch"]), float)}


def full_model_name() -> str:
    """The name a new full-model document is stored under (calibration/fullmodel_<UTC stamp>)."""
    return STORE_PREFIX + datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")


def _params_si(batch_doc: dict) -> list:
    from labkit.calib.fullmodel_result import USER_UNITS

    out = []
    for g in fm.GROUPS:
        k, _, key = USER_UNITS[g]
        out += [v / k for v in batch_doc[key]["value"]]
    return out


def stored_full_model(session) -> dict | None:
    """The newest stored full-model document of a session, or None."""
    found = session.result(STORE_PREFIX)
    return None if found is None else dict(found.attrs["full_model"])


def model_from_doc(estimate_doc: dict) -> FullModel:
    """A FullModel from its JSON form (FullModel.to_json_dict)."""
    from labkit.calib.fullmodel_result import USER_UNITS

    p = np.asarray(_params_si(estimate_doc), float)
    names = estimate_doc["correlation"]["names"]
    idx = np.array([fm.NAMES.index(n) for n in names], int)
    sig = np.zeros(fm.N_PARAMS)
    for g in fm.GROUPS:
        k, _, key = USER_UNITS[g]
        sig[fm.group_slice(g)] = np.asarray(estimate_doc[key]["sigma"], float) / k
    corr = np.asarray(estimate_doc["correlation"]["matrix"], float).reshape(idx.size, idx.size)
    cov = corr * np.outer(sig[idx], sig[idx])
    return FullModel(params=p, estimated=idx, covariance=cov, method=estimate_doc["method"],
                     n_segments=int(estimate_doc.get("n_segments") or 0),
                     chi2=estimate_doc.get("chi2"), dof=estimate_doc.get("dof"),
                     condition=estimate_doc.get("condition"),
                     notes=list(estimate_doc.get("notes") or []))


def summary_table(doc: dict) -> str:
    """What `labkit calibrate` prints after the bias table."""
    lines = [f"full model: {doc['rule']}; groups {', '.join(doc['groups'])}; +- is 1 sigma"]
    if doc.get("noise"):
        lines.append(NoiseAssumptions(**{k: v for k, v in doc["noise"].items()
                                         if k not in ("units", "white_noise")}).line())
    for c in doc.get("checks") or []:
        if c["verdict"] != "ok":
            lines.append(f"record {c['label']!r} {c['verdict']}: " + "; ".join(c["reasons"]))
    lines.append(model_from_doc(doc["batch"]).summary_table())
    test = doc["batch"].get("record_test")
    if test:
        flagged = test["flagged"]
        lines.append(f"record residual test: {len(test['labels'])} records, "
                     + (f"{len(flagged)} inconsistent with the model (p < "
                        f"{test['p_limit']:.2g}): {', '.join(flagged)}" if flagged else
                        f"all consistent with the model (smallest p {min(test['p_value']):.2g})"))
    ag = doc["agreement"]
    if ag.get("available"):
        lines.append(f"sigma-point filter agrees with the batch estimate: max |z| "
                     f"{ag['max_abs_z']:.2f}, rms {ag['rms_z']:.2f} over {len(ag['names'])} "
                     "parameters (z = difference / hypot of the two sigmas)")
    else:
        lines.append(f"sigma-point filter: not available ({ag.get('reason')})")
    rec = doc["records"]
    before = np.abs(np.asarray(rec["residual_before"], float))
    after = np.abs(np.asarray(rec["residual_after"], float))
    lines.append(f"record means, largest |error| before -> after compensation: accel "
                 f"{before[:, :3].max():.4g} -> {after[:, :3].max():.3g} m/s^2, gyro "
                 f"{before[:, 3:].max():.4g} -> {after[:, 3:].max():.3g} deg/s")
    return "\n".join(lines)


@dataclass
class SessionCalibration:
    """`labkit calibrate` of one session: the bias result (the 15-state filter's; the full
    model's biases when that filter cannot run on the session and the full model can), the
    full-model document (None when it does not apply) and why."""

    result: object                    # CalibResult
    full_model: dict | None
    decision: Decision
    model: FullModel | None = None    # the batch estimate, for --export-model
    warnings: tuple = ()              # what the user should hear (stored results left out, ...)
    new_result: bool = False          # the bias result is new (not the session's stored one)
    new_full_model: bool = False      # the full-model document is new (fitted here)

    def to_store(self, session_path) -> list:
        """(name, arrays, attrs) of what is new, as SessionStore.add_result takes them."""
        from labkit.calib.run import result_entry

        out = [result_entry(session_path, self.result)] if self.new_result else []
        if self.new_full_model:
            out.append((full_model_name(), full_model_arrays(self.full_model),
                        {"full_model": self.full_model}))
        return out

    def to_json_dict(self, session_path=None) -> dict:
        d = self.result.to_json_dict(session_path)
        if self.full_model is not None:
            d["full_model"] = self.full_model
        return d


def bias_result_from_full(run: FullModelRun, data: CalibInput, why: str):
    """A CalibResult whose biases are the full model's (batch), for a session the 15-state
    filter cannot calibrate (e.g. a record with an IMU axis vertical, where its attitude
    angles are singular)."""
    from labkit.calib.result import FULL_MODEL_BIAS, CalibResult

    b = run.batch
    ab, sab = b.value("accel_bias"), b.sigma("accel_bias")
    gd, sgd = np.rad2deg(b.value("gyro_bias")), np.rad2deg(b.sigma("gyro_bias"))
    cov_idx = [int(np.flatnonzero(b.estimated == i)[0]) for i in
               list(range(fm.N_PARAMS)[fm.group_slice("accel_bias")])
               + list(range(fm.N_PARAMS)[fm.group_slice("gyro_bias")])]
    t = np.asarray(data.t_s, float)
    return CalibResult(
        accel_bias_mps2=ab, accel_bias_sigma_mps2=sab, gyro_drift_dps=gd,
        gyro_drift_sigma_dps=sgd, convergence_time_s=None, residuals={}, history={},
        final_nav_error=None, final_nav_sigma={},
        config={"estimator": "full model, batch least squares over record means",
                "groups": list(run.design.groups)},
        n_samples=int(t.size), duration_s=float(t[-1] - t[0]) if t.size else 0.0,
        nominal_rate_hz=float(data.nominal_rate_hz), n_states=0,
        bias_covariance=b.covariance[np.ix_(cov_idx, cov_idx)],
        record=dict((data.meta or {}).get("record") or {}), bias_kind=FULL_MODEL_BIAS,
        notes=[f"the 15-state filter cannot calibrate this session ({why}); the biases are the "
               "full model's (batch), free of the scale factors and misalignments a "
               "single-orientation bias absorbs"])


def calibrate_opened(session, mode: str = "auto", reuse: bool = True, with_filter: bool = True,
                     noise: NoiseRequest | None = None, progress=None,
                     **bias_kw) -> SessionCalibration:
    """The bias calibration of an opened session plus the full model when the rule says it
    applies, the input built once and the model decided once. bias_kw: the arguments of
    labkit.calib.run.calibrate_configured (config, mounting sigmas, warm start); noise: the
    noise model and figures asked for (labkit.calib.noise), for both. Nothing is stored: the
    result says what is new (new_result, new_full_model), for the caller to store."""
    from labkit.calib import run

    data = None
    dec = Decision(False, "--model bias")
    doc, model, bias_error, new_full = None, None, None, False
    if mode != "bias":
        data = run.session_input(session, _bias_config(session, noise, bias_kw))
        dec = decide(data, mode, _mounting(session))
    try:
        res = run.calibrate_configured(session, progress=progress, reuse=reuse, noise=noise,
                                       data=data, **bias_kw)
    except LabkitError as e:
        if not dec.applies:
            raise
        res, bias_error = None, str(e).replace(f"{session.path}: ", "")
    new_result = res is not None and not run.is_stored(session, res)
    if dec.applies:
        stored = stored_full_model(session) if reuse else None
        wanted = to_jsonable(noise_assumptions(session, noise, "measured").to_dict())
        if stored is not None and stored.get("groups") == list(dec.design.groups) \
                and stored.get("noise") == wanted and "checks" in stored:
            doc = stored
            model = model_from_doc(doc["batch"])
        else:
            _, fit = full_model_of_session(session, data, mode, with_filter, noise)
            doc, model, new_full = fit.to_json_dict(dec.reason), fit.batch, True
            doc["timing"] = run.record_timing(session, [s.label for s in data.segments])
        if res is None:
            res = bias_result_from_full(ModelView(model, dec.design), data, bias_error)
            res.noise = dict(doc.get("noise") or {})
            res.data_checks = list(doc.get("checks") or [])
            res.timing = dict(doc.get("timing") or {})
    return SessionCalibration(res, doc, dec, model, tuple(session.result_problems),
                              new_result, new_full)


def _bias_config(session, noise, bias_kw):
    """The configuration whose input the bias filter reads (a long record's reduction is set by
    it), so the full model's decision and fit read the same one input."""
    from labkit.calib import run

    if bias_kw.get("config") is not None:
        return bias_kw["config"]
    return run.config_for_session(session, tilt_sigma_deg=bias_kw.get("tilt_sigma_deg"),
                                  heading_sigma_deg=bias_kw.get("heading_sigma_deg"),
                                  noise=noise_assumptions(session, noise, "station"))


@dataclass
class ModelView:
    """A batch estimate and its design, as bias_result_from_full reads them."""

    batch: FullModel
    design: Design


def sim_truth_params(session) -> np.ndarray | None:
    """The simulated unit's parameters in this model (fm.truth_params of the session's stored
    simulator truth, with the world's mount rotation), or None for a session without it."""
    truth = session.sim_truth or {}
    sensor = truth.get("sensor")
    if not sensor:
        return None
    mount = np.deg2rad(np.asarray(truth.get("mount_misalignment_deg") or (0, 0, 0), float))
    return fm.truth_params(sensor, tuple(mount))
