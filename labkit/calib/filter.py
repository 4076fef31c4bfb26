"""The calibration filter driver: CalibInput in, CalibResult out.

15 states (navigation + accelerometer biases + gyro drifts), or 9 with the biases held at given
values; plus free integration of the mechanization (thesis section 4.3, cases 1 to 4).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, fields

import numpy as np

from labkit.nav import kernels, spkf
from labkit.calib.data import CalibInput
from labkit.calib.mounting import mounting_effect
from labkit.calib.models import (CIRCULAR, P0_APPENDIX_A, R_APPENDIX_A, CalibInputError,
                                 initial_state, measurement_schedule, reference_track)
from labkit.calib.result import NAV_KEYS, CalibResult
from labkit.core.angles import wrap_rad
from labkit.core.errors import ConfigError
from labkit.core import earth
from labkit.core.station import HEADING_SIGMA_DEG, TILT_SIGMA_DEG
from labkit.nav import strapdown

_RETIRED = {"convergence_fraction"}     # settings older results carry; ignored on loading

_FAILURES = {
    kernels.FAIL_PREDICT_CHOL: "covariance is not positive definite (Cholesky of (n+kappa) P"
                               " failed before predicting to this sample)",
    kernels.FAIL_UPDATE_CHOL: "innovation covariance P[:9,:9] + R is not positive definite",
    kernels.FAIL_NONFINITE: "state or covariance became non-finite (check the samples)",
}


@dataclass
class FilterConfig:
    """Filter settings. Angles in degrees at this edge, SI inside.

    n_states: 15 (biases estimated) or 9 (biases fixed at fixed_accel_bias_mps2 /
      fixed_gyro_drift_dps, the thesis's cases 3 and 4).
    kappa: Julier sigma-point parameter; 0 (default) makes every weight non-negative
      (W0 = 0, Wj = 1/(2n)) so the predicted covariance stays positive semi-definite.
      Any kappa with n + kappa > 0 is accepted; a negative W0 is the user's risk and a lost
      positive definiteness raises FilterError naming the sample.
    measurement_rate_hz: None updates at every sample covered by a segment.
    arw_dps_rthz: gyro white-noise density in deg/s/sqrt(Hz) (= deg/sqrt(s)); default
      4.5 deg/sqrt(h) / 60, the data-sheet bound.
    vrw_mps_rthz: accelerometer white-noise density in (m/s^2)/sqrt(Hz) (= m/s/sqrt(s));
      default 1 m/s/sqrt(h) / 60.
    *_bias_instability_*: 1-sigma of a first-order Markov bias with time constant
      bias_correlation_time_s, modelled over a record as a random walk of PSD 2 sigma^2 / tau.
      The data sheet gives no in-run figure; 0 (default) is the thesis's constant bias.
    p0_diag, r_diag: appendix A of the thesis (SI: rad^2, m^2, (m/s)^2, (m/s^2)^2, (rad/s)^2).
      accel_bias_sigma0_mps2 / gyro_drift_sigma0_dps (default: the data sheet) replace the bias
      block of P0; None keeps appendix A's.
    initial_accel_bias_mps2 / initial_gyro_drift_dps: the 15-state initial estimate.
    tilt_sigma_deg / heading_sigma_deg: 1-sigma of the IMU case's unknown rotation on the table
      (about its x, y axes / its z axis), a constant of the mounting. Not a filter input: its
      effect on the biases is added to their sigma after the run (labkit.calib.mounting).
      Default: the thesis's appendix-A attitude sigmas (0.05 and 0.2 deg) read as what they can
      only be, the mounting's; mounting_source says where the values came from.
    convergence_sigmas / convergence_hold_fraction: the convergence band (x final 1-sigma) and
      the last fraction of the record the estimates must be seen to stay inside it.
    static_average_s: reduce static segments to averaged increments over this interval
      (labkit.calib.reduce; docs/scale.md, "Long records"); None filters every sample.
    """

    n_states: int = 15
    fixed_accel_bias_mps2: tuple = (0.0, 0.0, 0.0)
    fixed_gyro_drift_dps: tuple = (0.0, 0.0, 0.0)
    initial_accel_bias_mps2: tuple = (0.0, 0.0, 0.0)
    initial_gyro_drift_dps: tuple = (0.0, 0.0, 0.0)
    kappa: float = 0.0
    measurement_rate_hz: float | None = None
    arw_dps_rthz: float = 4.5 / 60.0
    vrw_mps_rthz: float = 1.0 / 60.0
    accel_bias_instability_mps2: float = 0.0
    gyro_bias_instability_dps: float = 0.0
    bias_correlation_time_s: float = 3600.0
    p0_diag: tuple = P0_APPENDIX_A
    r_diag: tuple = R_APPENDIX_A
    # Bias prior from the data sheet (accel bias < 12 mg, gyro bias < 1 deg/s: the bound taken as
    # about 2 sigma). The thesis's appendix A prior (0.001 m/s^2, 0.005 deg/s) is 50-70 sigma
    # away from the biases it then reported and holds the estimates back for many minutes;
    # pass None to use it (p0_diag).
    accel_bias_sigma0_mps2: float | None = 0.06
    gyro_drift_sigma0_dps: float | None = 0.5
    tilt_sigma_deg: float = TILT_SIGMA_DEG
    heading_sigma_deg: float = HEADING_SIGMA_DEG
    mounting_source: str = "labkit default (thesis appendix A attitude sigmas)"
    # Static segments averaged over intervals of this many seconds before filtering
    # (labkit.calib.reduce; None: every sample). For day-long static records.
    static_average_s: float | None = None
    max_history_rows: int = 2000
    convergence_sigmas: float = 3.0
    convergence_hold_fraction: float = 0.2
    engine: str = "numba"

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "FilterConfig":
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k not in _RETIRED}
        unknown = set(d) - names
        if unknown:
            raise ConfigError("FilterConfig", None, sorted(unknown)[0], "unknown setting")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @classmethod
    def warm_start(cls, previous: CalibResult, sigma_scale: float = 1.0, base=None, **overrides):
        """A 15-state config starting from a previous result's biases and 1-sigma (thesis 4.2,
        figures 4.3, 4.5, 4.7): the previous record's sigma (noise + mounting) x sigma_scale
        becomes the prior. `base` (default: the previous result's configuration) gives the rest."""
        if base is None:
            base = cls.from_dict(previous.config) if previous.config else cls()
        d = base.to_dict()
        d.update(n_states=15,
                 initial_accel_bias_mps2=list(map(float, previous.accel_bias_mps2)),
                 initial_gyro_drift_dps=list(map(float, previous.gyro_drift_dps)),
                 accel_bias_sigma0_mps2=None, gyro_drift_sigma0_dps=None)
        p0 = list(d["p0_diag"])
        p0[9:12] = (np.asarray(previous.accel_bias_sigma_mps2, float) * sigma_scale) ** 2
        p0[12:15] = np.deg2rad(np.asarray(previous.gyro_drift_sigma_dps, float) * sigma_scale) ** 2
        d["p0_diag"] = [float(v) for v in p0]
        d.update(overrides)
        return cls.from_dict(d)

    # -- derived quantities ------------------------------------------------------------------
    def validate(self) -> None:
        def bad(field, msg):
            raise ConfigError("FilterConfig", None, field, msg)

        if self.n_states not in (9, 15):
            bad("n_states", f"must be 9 or 15, got {self.n_states!r}")
        if not self.n_states + self.kappa > 0:
            bad("kappa", f"n_states + kappa must be > 0, got kappa={self.kappa!r}")
        if self.measurement_rate_hz is not None and not self.measurement_rate_hz > 0:
            bad("measurement_rate_hz", f"must be > 0 or None, got {self.measurement_rate_hz!r}")
        for name in ("arw_dps_rthz", "vrw_mps_rthz", "accel_bias_instability_mps2",
                     "gyro_bias_instability_dps"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and v >= 0 and math.isfinite(v)):
                bad(name, f"must be a finite number >= 0, got {v!r}")
        if not self.bias_correlation_time_s > 0:
            bad("bias_correlation_time_s", "must be > 0")
        if len(self.p0_diag) != 15 or not all(v > 0 for v in self.p0_diag):
            bad("p0_diag", "needs 15 positive variances")
        if len(self.r_diag) != 9 or not all(v > 0 for v in self.r_diag):
            bad("r_diag", "needs 9 positive variances")
        for name in ("fixed_accel_bias_mps2", "fixed_gyro_drift_dps",
                     "initial_accel_bias_mps2", "initial_gyro_drift_dps"):
            if len(getattr(self, name)) != 3:
                bad(name, "needs 3 values (x, y, z)")
        for name in ("accel_bias_sigma0_mps2", "gyro_drift_sigma0_dps"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                bad(name, "must be > 0 or None")
        for name in ("tilt_sigma_deg", "heading_sigma_deg"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and 0 <= v <= 45 and math.isfinite(v)):
                bad(name, f"must be a number of degrees in [0, 45], got {v!r}")
        if not self.convergence_sigmas > 0:
            bad("convergence_sigmas", "must be > 0")
        if not 0 <= self.convergence_hold_fraction < 1:
            bad("convergence_hold_fraction", "must be in [0, 1)")
        if self.static_average_s is not None and not (
                isinstance(self.static_average_s, numbers.Real) and 0 < self.static_average_s
                <= 60 and math.isfinite(self.static_average_s)):
            bad("static_average_s", f"must be in (0, 60] s or None, got {self.static_average_s!r}")
        if self.max_history_rows < 2:
            bad("max_history_rows", "must be >= 2")
        if self.engine not in ("numba", "numpy"):
            bad("engine", f"must be 'numba' or 'numpy', got {self.engine!r}")

    def noise_psds(self):
        """(q_accel, q_gyro, q_accel_bias, q_gyro_bias) in SI PSDs."""
        q_a = self.vrw_mps_rthz ** 2
        q_g = math.radians(self.arw_dps_rthz) ** 2
        tau = self.bias_correlation_time_s
        q_ba = 2.0 * self.accel_bias_instability_mps2 ** 2 / tau
        q_bg = 2.0 * math.radians(self.gyro_bias_instability_dps) ** 2 / tau
        return q_a, q_g, q_ba, q_bg

    def p0_matrix(self):
        p = np.array(self.p0_diag, float)
        if self.accel_bias_sigma0_mps2 is not None:
            p[9:12] = self.accel_bias_sigma0_mps2 ** 2
        if self.gyro_drift_sigma0_dps is not None:
            p[12:15] = math.radians(self.gyro_drift_sigma0_dps) ** 2
        return np.diag(p[: self.n_states])

    def bias_start(self):
        """(accel m/s^2, gyro rad/s) at the start: estimates (15) or the fixed values (9)."""
        if self.n_states == 15:
            a, g = self.initial_accel_bias_mps2, self.initial_gyro_drift_dps
        else:
            a, g = self.fixed_accel_bias_mps2, self.fixed_gyro_drift_dps
        return np.asarray(a, float), np.deg2rad(np.asarray(g, float))


# -- input checks ---------------------------------------------------------------------------
def _arrays(data: CalibInput):
    t = np.ascontiguousarray(data.t_s, dtype=float)
    gyro = np.ascontiguousarray(np.deg2rad(np.asarray(data.rate_dps, float)))
    accel = np.ascontiguousarray(data.accel_mps2, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise CalibInputError(f"t_s: need a 1-D array of at least 2 samples, got shape {t.shape}")
    for name, a in (("rate_dps", gyro), ("accel_mps2", accel)):
        if a.shape != (t.size, 3):
            raise CalibInputError(f"{name}: expected shape ({t.size}, 3), got {a.shape}")
        bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
        if bad.size:
            raise CalibInputError(f"{name}: non-finite value at sample {bad[0]}")
    dt = np.diff(t)
    bad = np.flatnonzero(~(dt > 0))
    if bad.size or not np.isfinite(t).all():
        i = int(bad[0]) + 1 if bad.size else int(np.flatnonzero(~np.isfinite(t))[0])
        raise CalibInputError(f"t_s: times must be finite and strictly increasing (sample {i})")
    return t, gyro, accel


def _history_step(n, max_rows):
    return max(1, math.ceil((n - 1) / (max_rows - 1)))


def _convergence(t, est, sd, n_sig, hold_fraction, record: dict) -> dict:
    """When the estimates settle: the first history time after which every estimate stays within
    n_sig x the final 1-sigma band around its final value.

    A record shorter than its procedure asked is held to the band the planned record would have
    reached (white noise: sigma x sqrt(recorded / planned)): its own final value is the end of a
    short record, not the estimate the procedure was designed for. Not reached when no such
    time exists or when it falls in the last `hold_fraction` of the record, where staying inside
    has not been seen for long."""
    t_rel = t - t[0]
    span = float(t_rel[-1]) if t.size else 0.0
    recorded, planned = record.get("recorded_s"), record.get("planned_s")
    scale = 1.0
    band_of = "the final 1-sigma of this record"
    if recorded and planned and recorded < planned:
        scale = math.sqrt(recorded / planned)
        band_of = (f"the final 1-sigma the planned {planned:.0f} s record would reach (this "
                   f"record's x {scale:.2f})")
    out = {"band_sigmas": float(n_sig), "band": band_of, "hold_fraction": float(hold_fraction),
           "time_s": None, "reached": False, "reason": ""}
    band = n_sig * sd[-1] * scale
    outside = np.any(np.abs(est - est[-1]) > band, axis=1)
    if not outside.any():
        t_c = 0.0
    else:
        last = int(np.flatnonzero(outside)[-1])
        if last >= t.size - 1:
            out["reason"] = f"the estimates are outside {band_of} at the end of the record"
            return out
        t_c = float(t_rel[last + 1])
    if t_c > (1.0 - hold_fraction) * span:
        out["reason"] = (f"settled only at {t_c:.0f} s of {span:.0f} s: the record ends before "
                         f"the estimates are seen to stay inside {band_of}")
        return out
    out.update(time_s=t_c, reached=True)
    return out


def _nav_units(err9):
    """nav_errors output (north, east, down m; m/s; rad) -> NAV_KEYS units (height up, deg)."""
    out = np.array(err9, float, copy=True)
    out[..., 2] = -out[..., 2]
    out[..., 6:9] = np.rad2deg(out[..., 6:9])
    return out


def _nav_sigma_units(sd15, lat, h):
    r_m, r_n = earth.radii_m(lat)
    out = np.array(sd15[..., :9], float, copy=True)
    out[..., 0] *= r_m + h
    out[..., 1] *= (r_n + h) * np.cos(lat)
    out[..., 6:9] = np.rad2deg(out[..., 6:9])
    return out


def filter_problem(data: CalibInput, config: FilterConfig) -> dict:
    """The plain arrays the filter runs on (SI), checked: also what an external UKF needs.

    Keys: t, gyro (rad/s), accel, z (per-sample reference, N x 9), do_update, covered, x0 (15,),
    P0 (n x n), r_diag (9,), n, kappa, q_accel, q_gyro, q_accel_bias, q_gyro_bias, circ, every.
    """
    config.validate()
    if config.static_average_s is not None and data.hold is None and data.segments:
        from labkit.calib.reduce import reduce_input
        data = reduce_input(data, config.static_average_s, config.measurement_rate_hz)
    t, gyro, accel = _arrays(data)
    if not data.segments:
        raise CalibInputError("no segments: the filter needs the reference motion of at least"
                              " one segment (static or rate)")
    ref, covered = reference_track(data)
    if not covered.any():
        raise CalibInputError("no sample lies inside any segment")
    q_a, q_g, q_ba, q_bg = config.noise_psds()
    if data.hold is not None:          # averaged: the reducer applied the measurement schedule
        held = {"hold": np.ascontiguousarray(data.hold, dtype=np.bool_),
                "r_weight": np.ascontiguousarray(data.r_weight, dtype=float),
                "represented": int(data.meta.get("reduction", {}).get("samples_represented",
                                                                        t.size))}
        do_update = covered & (held["r_weight"] > 0)
        held["r_weight"] = np.maximum(held["r_weight"], 1.0)
    else:
        held = {}
        do_update = measurement_schedule(t, covered, config.measurement_rate_hz)
    return {"t": t, "gyro": gyro, "accel": accel, "z": np.ascontiguousarray(ref),
            "do_update": do_update, "covered": covered, **held,
            "x0": initial_state(data, ref, covered, *config.bias_start()),
            "P0": config.p0_matrix(), "r_diag": np.array(config.r_diag, float),
            "n": config.n_states, "kappa": float(config.kappa),
            "q_accel": q_a, "q_gyro": q_g, "q_accel_bias": q_ba, "q_gyro_bias": q_bg,
            "circ": CIRCULAR.copy(), "every": _history_step(t.size, config.max_history_rows)}


_KERNEL_ARGS = ("t", "gyro", "accel", "z", "do_update", "x0", "P0", "r_diag", "n", "kappa",
                "q_accel", "q_gyro", "q_accel_bias", "q_gyro_bias", "circ", "every")


# Euler angles (roll, pitch, yaw) are singular at pitch +-90 deg: an IMU axis vertical. The
# filter's attitude then cannot be propagated or compared with the reference.
VERTICAL_PITCH_DEG = 85.0


def vertical_records(data: CalibInput) -> list[str]:
    """Labels of the segments whose reference pitch lies within 5 deg of +-90 deg."""
    return [s.label for s in data.segments if abs(abs(s.attitude_deg[1]) - 90.0)
            < 90.0 - VERTICAL_PITCH_DEG]


def _run(data: CalibInput, config: FilterConfig):
    vertical = vertical_records(data)
    if vertical:
        raise CalibInputError(
            f"{len(vertical)} record(s) hold an IMU axis vertical (pitch 90 deg: "
            f"{', '.join(vertical[:4])}{', ...' if len(vertical) > 4 else ''}), where the "
            "15-state filter's Euler angles are singular; a multi-position session is "
            "calibrated by the full model (labkit calibrate --model full), or record the "
            "biases with the x and y axes level")
    pb = filter_problem(data, config)
    args = [pb[k] for k in _KERNEL_ARGS]
    if "hold" in pb:
        runner = kernels.run_filter_held if config.engine == "numba" else spkf.run_reference
        out = runner(*args, pb["hold"], pb["r_weight"])
    else:
        runner = kernels.run_filter if config.engine == "numba" else spkf.run_reference
        out = runner(*args)
    status, idx = int(out[0]), int(out[1])
    if status != kernels.OK:
        raise spkf.FilterError(_FAILURES[status], idx, float(pb["t"][idx]))
    return pb["t"], pb["z"], pb["covered"], pb["every"], out, pb.get("represented", pb["t"].size)


def _prior_notes(config: FilterConfig, x, limit=4.0):
    """Warn when a bias ended many prior sigmas from its start: P0 was too tight for the unit
    and the estimate is pulled toward the initial value (a Bayesian shrinkage, not noise)."""
    p0 = np.diag(config.p0_matrix())
    a0, g0 = config.bias_start()
    start = np.r_[a0, g0]
    notes = []
    for i, name in enumerate(("accel bias x", "accel bias y", "accel bias z",
                              "gyro drift x", "gyro drift y", "gyro drift z")):
        z = abs(x[9 + i] - start[i]) / math.sqrt(p0[9 + i])
        if z > limit:
            knob = "accel_bias_sigma0_mps2" if i < 3 else "gyro_drift_sigma0_dps"
            notes.append(f"{name} ended {z:.0f} prior sigmas from its initial value: P0 is too"
                         f" tight for this unit and shrinks the estimate; widen {knob}"
                         " or warm-start from a previous result")
    return notes


def calibrate(data: CalibInput, config: FilterConfig = FilterConfig()) -> CalibResult:
    """Run the sigma-point filter over the whole record and collect the result."""
    t, ref, covered, every, out, n_represented = _run(data, config)
    _, _, x, P, hist_t, hist_x, hist_sd, innov_sum, innov_sq, n_upd, nis_sum = out
    n = config.n_states
    lat0, h0 = ref[0, 0], ref[0, 2]
    r_m, r_n = earth.radii_m(lat0)
    scale = np.ones(9)
    scale[0], scale[1] = r_m + h0, (r_n + h0) * math.cos(lat0)
    scale[6:9] = math.degrees(1.0)
    residuals = {}
    for i, key in enumerate(NAV_KEYS):
        if n_upd:
            mean = innov_sum[i] / n_upd
            ms = innov_sq[i] / n_upd
            residuals[key] = {"mean": mean * scale[i],
                              "std": math.sqrt(max(ms - mean * mean, 0.0)) * scale[i],
                              "rms": math.sqrt(ms) * scale[i]}
        else:
            residuals[key] = {"mean": None, "std": None, "rms": None}
    rows = np.minimum(np.arange(hist_t.size) * every, t.size - 1)
    nav_err = np.full((hist_t.size, 9), np.nan)
    ok = covered[rows]
    nav_err[ok] = _nav_units(strapdown.nav_errors(hist_x[ok, :9], ref[rows[ok]]))
    nav_sd = _nav_sigma_units(hist_sd, hist_x[:, 0], hist_x[:, 2])
    history = {
        "t_s": hist_t,
        "accel_bias_mps2": hist_x[:, 9:12].copy(),
        "accel_bias_sigma_mps2": hist_sd[:, 9:12].copy(),
        "gyro_drift_dps": np.rad2deg(hist_x[:, 12:15]),
        "gyro_drift_sigma_dps": np.rad2deg(hist_sd[:, 12:15]),
        "nav_sigma": nav_sd,
        "nav_error": nav_err,
    }
    conv = {}
    record = dict((data.meta or {}).get("record") or {})
    if n == 15:
        est = np.hstack([history["accel_bias_mps2"], history["gyro_drift_dps"]])
        sd = np.hstack([history["accel_bias_sigma_mps2"], history["gyro_drift_sigma_dps"]])
        conv = _convergence(hist_t, est, sd, config.convergence_sigmas,
                            config.convergence_hold_fraction, record)
    final_err = None
    if covered[-1]:
        e = _nav_units(strapdown.nav_errors(x[:9], ref[-1]))
        final_err = {k: float(v) for k, v in zip(NAV_KEYS, e)}
    final_sd = {k: float(v) for k, v in zip(NAV_KEYS, nav_sd[-1])}
    sd_final = np.sqrt(np.clip(np.diag(P), 0.0, None))
    notes = _record_notes(record) + (_prior_notes(config, x) if n == 15 else [])
    split = _with_mounting(data, config, P) if n == 15 else {}
    if split:
        notes += _mounting_notes(split)
    sigmas = {"accel_bias_sigma_mps2": sd_final[9:12].copy(),
              "gyro_drift_sigma_dps": np.rad2deg(sd_final[12:15])}
    sigmas.update(split)
    if config.static_average_s is not None:
        notes.append(f"static segments averaged over {config.static_average_s:g} s intervals "
                     f"before filtering ({n_represented} samples in {t.size} filter steps); "
                     "the innovation statistics are those of the averaged updates")
    return CalibResult(
        accel_bias_mps2=x[9:12].copy(), gyro_drift_dps=np.rad2deg(x[12:15]),
        convergence_time_s=conv.get("time_s"), residuals=residuals, history=history,
        final_nav_error=final_err, final_nav_sigma=final_sd, config=config.to_dict(),
        n_samples=int(n_represented), duration_s=float(t[-1] - t[0]),
        nominal_rate_hz=float(data.nominal_rate_hz), n_states=n, n_updates=int(n_upd),
        nis_mean=float(nis_sum / n_upd) if n_upd else None,
        final_state=x.copy(), final_covariance=P.copy(), notes=notes, convergence=conv,
        record=record, **sigmas)


def _with_mounting(data: CalibInput, config: FilterConfig, P) -> dict:
    """The CalibResult fields that split the bias sigma into noise and mounting (noise + the
    mounting's J S J^T; labkit.calib.mounting)."""
    eff = mounting_effect(data, config.tilt_sigma_deg, config.heading_sigma_deg)
    noise = np.sqrt(np.clip(np.diag(P)[9:15], 0.0, None))
    total = P[9:15, 9:15] + eff.covariance_si
    sd = np.sqrt(np.diag(total))
    return {"accel_bias_sigma_mps2": sd[0:3], "gyro_drift_sigma_dps": np.rad2deg(sd[3:6]),
            "accel_bias_noise_sigma_mps2": noise[0:3],
            "gyro_drift_noise_sigma_dps": np.rad2deg(noise[3:6]),
            "accel_bias_mounting_sigma_mps2": eff.accel_sigma_mps2,
            "gyro_drift_mounting_sigma_dps": eff.gyro_sigma_dps,
            "bias_covariance": total,
            "mounting": {"tilt_sigma_deg": eff.tilt_sigma_deg,
                         "heading_sigma_deg": eff.heading_sigma_deg,
                         "source": config.mounting_source,
                         "jacobian_si": eff.jacobian_si}}


def _mounting_notes(split: dict) -> list[str]:
    out = []
    for q, unit, noise_k, mount_k in (("accel bias", "m/s^2", "accel_bias_noise_sigma_mps2",
                                       "accel_bias_mounting_sigma_mps2"),
                                      ("gyro drift", "deg/s", "gyro_drift_noise_sigma_dps",
                                       "gyro_drift_mounting_sigma_dps")):
        noise, mount = split[noise_k], split[mount_k]
        axes = [a for a, n_, m_ in zip("xyz", noise, mount) if m_ > n_]
        if axes:
            m = split["mounting"]
            out.append(f"{q} {', '.join(axes)} limited by the mounting, not the noise: "
                       f"{', '.join(f'{v:.1e}' for v, a in zip(mount, 'xyz') if a in axes)} "
                       f"{unit} from a {m['tilt_sigma_deg']:g} deg tilt / "
                       f"{m['heading_sigma_deg']:g} deg heading sigma ({m['source']}) against "
                       f"{', '.join(f'{v:.1e}' for v, a in zip(noise, 'xyz') if a in axes)} "
                       "from the noise; a longer record will not improve them")
    return out


def _record_notes(record: dict) -> list[str]:
    if not record or record.get("complete", True):
        return []
    return [f"incomplete record: {record.get('reason')}; these estimates are not those of the "
            "planned record, and `labkit report` leaves them out of repeatability unless asked "
            "(--include-incomplete)"]


# -- free integration and the thesis's table 4.5 -----------------------------------------------
def _state_dict(x):
    return {"lat_deg": math.degrees(x[0]), "lon_deg": math.degrees(x[1]), "h_m": float(x[2]),
            "v_n_mps": float(x[3]), "v_e_mps": float(x[4]), "v_d_mps": float(x[5]),
            "roll_deg": math.degrees(wrap_rad(x[6])),
            "pitch_deg": math.degrees(x[7]), "yaw_deg": math.degrees(wrap_rad(x[8]))}


def _error_summary(x, ref_last):
    e = _nav_units(strapdown.nav_errors(x[:9], ref_last))
    d = {k: float(v) for k, v in zip(NAV_KEYS, e)}
    d["position_error_m"] = float(np.linalg.norm(e[0:3]))
    d["velocity_error_mps"] = float(np.linalg.norm(e[3:6]))
    d["attitude_error_deg"] = float(np.linalg.norm(e[6:9]))
    return d


def free_integration(data: CalibInput, accel_bias_mps2=(0.0, 0.0, 0.0),
                     gyro_drift_dps=(0.0, 0.0, 0.0)) -> dict:
    """Pure RK4 integration from the exact initial condition, biases held at the given values.

    Returns {"final_state": {...}, "errors": {NAV_KEYS..., position_error_m,
    velocity_error_mps, attitude_error_deg}} against the reference at the last sample.
    """
    t, gyro, accel = _arrays(data)
    ref, covered = reference_track(data)
    if not covered[0] or not covered[-1]:
        raise CalibInputError("free integration needs a reference at the first and last samples")
    x0 = initial_state(data, ref, covered, np.asarray(accel_bias_mps2, float),
                       np.deg2rad(np.asarray(gyro_drift_dps, float)))
    x, _, _ = kernels.integrate(t, gyro, accel, x0, t.size)
    return {"final_state": _state_dict(x), "errors": _error_summary(x, ref[-1])}


def compare_integration(data: CalibInput, calibrated: CalibResult,
                        config: FilterConfig | None = None) -> list[dict]:
    """The four cases of thesis table 4.5 on one record.

    1 free integration, biases zero; 2 free integration, calibrated biases held constant;
    3 9-state filter, biases zero; 4 9-state filter, calibrated biases held constant.
    Each dict: case, label, method, biases used, final_state, errors (final position (m),
    velocity (m/s), attitude (deg) errors against the reference at the last sample).
    """
    if config is None:
        config = FilterConfig.from_dict(calibrated.config) if calibrated.config else FilterConfig()
    ba = tuple(float(v) for v in calibrated.accel_bias_mps2)
    bg = tuple(float(v) for v in calibrated.gyro_drift_dps)
    zero = (0.0, 0.0, 0.0)
    cases = []
    for case, (label, a, g) in enumerate((("integration, biases zero", zero, zero),
                                          ("integration, calibrated biases", ba, bg)), start=1):
        r = free_integration(data, a, g)
        cases.append({"case": case, "label": label, "method": "integration", "n_states": None,
                      "accel_bias_mps2": list(a), "gyro_drift_dps": list(g), **r})
    d = config.to_dict()
    for case, (label, a, g) in enumerate((("9-state filter, biases zero", zero, zero),
                                          ("9-state filter, calibrated biases", ba, bg)), start=3):
        d.update(n_states=9, fixed_accel_bias_mps2=list(a), fixed_gyro_drift_dps=list(g))
        cfg = FilterConfig.from_dict(d)
        t, ref, covered, _, out, _ = _run(data, cfg)
        x = out[2]
        if not covered[-1]:
            raise CalibInputError("the last sample has no reference to compare against")
        cases.append({"case": case, "label": label, "method": "filter", "n_states": 9,
                      "accel_bias_mps2": list(a), "gyro_drift_dps": list(g),
                      "final_state": _state_dict(x), "errors": _error_summary(x, ref[-1])})
    return cases
