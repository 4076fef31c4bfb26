"""CalibResult: what a calibration run produced, as plain arrays and dicts (easy to store)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labkit.core.jsonconv import to_jsonable
from labkit.core.units import MG_MPS2

# What a bias estimate holds. A bias from one orientation (the 15-state filter) is the sensor's
# output minus its reference, which in that orientation also holds the scale factor x g and the
# misalignment x g; only a full model separates them.
APPARENT_BIAS = "apparent bias (includes scale factor x g and misalignment x g)"
FULL_MODEL_BIAS = "bias of the full model (scale factors and misalignments separated)"
# The unit of every field of the JSON whose name or block does not say it.
RESULT_UNITS = {
    "bias_covariance": "see bias_covariance_units",
    "final_state": ["rad (latitude)", "rad (longitude)", "m (height)", "m/s (v north)",
                    "m/s (v east)", "m/s (v down)", "rad (roll)", "rad (pitch)", "rad (yaw)",
                    "m/s^2 (accel bias x)", "m/s^2 (y)", "m/s^2 (z)", "rad/s (gyro drift x)",
                    "rad/s (y)", "rad/s (z)"],
    "final_covariance": "element (i, j) in the units of final_state i x final_state j",
    "residuals": "per key, the unit its name ends in (m, m/s, deg)",
    "final_nav_error": "per key, the unit its name ends in", "final_nav_sigma": "likewise",
    "nis_mean": "1 (normalised innovation squared, 9 states measured)",
    "n_samples": "samples", "n_updates": "updates", "n_states": "states",
    "nominal_rate_hz": "Hz", "duration_s": "s", "convergence_time_s": "s",
}
NAV_KEYS = ("north_m", "east_m", "height_m", "v_n_mps", "v_e_mps", "v_d_mps",
            "roll_deg", "pitch_deg", "yaw_deg")
AXES = ("x", "y", "z")
G_MG = MG_MPS2


@dataclass
class CalibResult:
    """Estimated biases with 1-sigma, convergence, residuals, decimated history, final errors.

    Three sigmas per bias, named apart:
      *_noise_sigma_*: the filter's own 1-sigma (white noise over this record, and the prior);
      *_mounting_sigma_*: what the unknown rotation of the IMU case on the table adds, a constant
        of the mounting (labkit.calib.mounting: g x tilt, rate x tilt or heading);
      *_sigma_* (accel_bias_sigma_mps2, gyro_drift_sigma_dps): both together, the 1-sigma of this
        record's estimate. The scatter to expect between turn-ons also holds the bias's in-run
        wander; the report predicts it from the Allan deviation (labkit.report.stats).
    bias_covariance: (6, 6) accel (m/s^2) then gyro (rad/s), noise + mounting.
    convergence_time_s: seconds from the first sample after which every bias estimate stays
      within convergence_sigmas x the final 1-sigma band around its final value; None when it
      is not reached (see `convergence` for the band used and why).
    record: how much of what the procedure asked the session holds ({} for an in-memory input).
    residuals: per measured state, statistics of the innovations z - H x^- over all updates,
      in north_m/east_m/height_m, m/s and degrees: {"mean", "std", "rms"}.
    history: "t_s" (m,), "accel_bias_mps2", "accel_bias_sigma_mps2", "gyro_drift_dps",
      "gyro_drift_sigma_dps" (m, 3; the filter's sigma over time), "nav_sigma" and "nav_error"
      (m, 9) in the units of NAV_KEYS (nav_error is NaN where the sample had no reference).
    final_nav_error / final_nav_sigma: estimate minus reference at the last sample, and the
      filter's 1-sigma there, keyed by NAV_KEYS (the thesis's table 4.2 in kind).
    final_state (15,) / final_covariance (15, 15): SI, the filter's, for a warm start.
    warm_start: where the initial estimate came from, when not from zero.
    notes: plain-language warnings (a short record, a prior too tight, mounting-limited axes).
    """

    accel_bias_mps2: np.ndarray
    accel_bias_sigma_mps2: np.ndarray
    gyro_drift_dps: np.ndarray
    gyro_drift_sigma_dps: np.ndarray
    convergence_time_s: float | None
    residuals: dict
    history: dict
    final_nav_error: dict | None
    final_nav_sigma: dict
    config: dict
    n_samples: int
    duration_s: float
    nominal_rate_hz: float
    n_states: int = 15
    n_updates: int = 0
    nis_mean: float | None = None
    final_state: np.ndarray = field(default_factory=lambda: np.zeros(15))
    final_covariance: np.ndarray = field(default_factory=lambda: np.zeros((15, 15)))
    notes: list = field(default_factory=list)
    accel_bias_noise_sigma_mps2: np.ndarray | None = None
    gyro_drift_noise_sigma_dps: np.ndarray | None = None
    accel_bias_mounting_sigma_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_drift_mounting_sigma_dps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias_covariance: np.ndarray | None = None
    mounting: dict = field(default_factory=dict)
    convergence: dict = field(default_factory=dict)
    record: dict = field(default_factory=dict)
    warm_start: dict | None = None
    bias_kind: str = APPARENT_BIAS
    noise: dict = field(default_factory=dict)       # the noise assumptions (labkit.calib.noise)
    data_checks: list = field(default_factory=list)   # RecordCheck.to_dict() per record
    timing: dict = field(default_factory=dict)        # how the records' sample times were got
    model_applied: dict | None = None   # the bias with the unit's full model taken off

    def __post_init__(self):
        # a result without the split (9 states, or stored before it) is all noise
        if self.accel_bias_noise_sigma_mps2 is None:
            self.accel_bias_noise_sigma_mps2 = np.asarray(self.accel_bias_sigma_mps2, float)
        if self.gyro_drift_noise_sigma_dps is None:
            self.gyro_drift_noise_sigma_dps = np.asarray(self.gyro_drift_sigma_dps, float)

    def limited_by(self, quantity: str) -> list[str]:
        """Per axis, 'mounting' where the mounting term exceeds the noise, else 'noise'."""
        if quantity == "accel_bias":
            noise, mount = self.accel_bias_noise_sigma_mps2, self.accel_bias_mounting_sigma_mps2
        else:
            noise, mount = self.gyro_drift_noise_sigma_dps, self.gyro_drift_mounting_sigma_dps
        return ["mounting" if m > n else "noise" for n, m in zip(noise, mount)]

    def to_json_dict(self, session_path=None, include_history: bool = False) -> dict:
        d = {
            "session": None if session_path is None else str(session_path),
            "bias_kind": self.bias_kind,
            "sigma": "every sigma is 1 sigma, in the unit of its value",
            "accel_bias": {"value": self.accel_bias_mps2, "sigma": self.accel_bias_sigma_mps2,
                           "sigma_noise": self.accel_bias_noise_sigma_mps2,
                           "sigma_mounting": self.accel_bias_mounting_sigma_mps2,
                           "limited_by": self.limited_by("accel_bias"), "unit": "m/s^2"},
            "gyro_drift": {"value": self.gyro_drift_dps, "sigma": self.gyro_drift_sigma_dps,
                           "sigma_noise": self.gyro_drift_noise_sigma_dps,
                           "sigma_mounting": self.gyro_drift_mounting_sigma_dps,
                           "limited_by": self.limited_by("gyro_drift"), "unit": "deg/s"},
            "bias_covariance": self.bias_covariance,
            "bias_covariance_units": {
                "order": [f"accel_bias_{a}" for a in AXES] + [f"gyro_drift_{a}" for a in AXES],
                "unit": ["m/s^2"] * 3 + ["rad/s"] * 3,
                "note": "element (i, j) in unit_i x unit_j"},
            "noise": self.noise,
            "data_checks": self.data_checks,
            "timing": self.timing,
            "model_applied": self.model_applied,
            "mounting": self.mounting,
            "convergence_time_s": self.convergence_time_s,
            "convergence": self.convergence,
            "record": self.record,
            "warm_start": self.warm_start,
            "n_states": self.n_states,
            "n_samples": self.n_samples,
            "n_updates": self.n_updates,
            "duration_s": self.duration_s,
            "nominal_rate_hz": self.nominal_rate_hz,
            "nis_mean": self.nis_mean,
            "residuals": self.residuals,
            "final_nav_error": self.final_nav_error,
            "final_nav_sigma": self.final_nav_sigma,
            "final_state": self.final_state,
            "final_covariance": self.final_covariance,
            "config": self.config,
            "notes": list(self.notes),
            "units": RESULT_UNITS,
        }
        if include_history:
            d["history"] = self.history
        return to_jsonable(d)

    @classmethod
    def from_json_dict(cls, d: dict) -> "CalibResult":
        hist = {k: np.asarray(v, float) for k, v in (d.get("history") or {}).items()}
        a, g = d["accel_bias"], d["gyro_drift"]

        def arr(block, key):
            v = block.get(key)
            return None if v is None else np.asarray(v, float)

        cov = d.get("bias_covariance")
        return cls(
            accel_bias_mps2=np.asarray(a["value"], float),
            accel_bias_sigma_mps2=np.asarray(a["sigma"], float),
            gyro_drift_dps=np.asarray(g["value"], float),
            gyro_drift_sigma_dps=np.asarray(g["sigma"], float),
            convergence_time_s=d.get("convergence_time_s"),
            residuals=d.get("residuals", {}), history=hist,
            final_nav_error=d.get("final_nav_error"), final_nav_sigma=d.get("final_nav_sigma", {}),
            config=d.get("config", {}), n_samples=int(d["n_samples"]),
            duration_s=float(d["duration_s"]), nominal_rate_hz=float(d["nominal_rate_hz"]),
            n_states=int(d.get("n_states", 15)), n_updates=int(d.get("n_updates", 0)),
            nis_mean=d.get("nis_mean"),
            final_state=np.asarray(d.get("final_state", np.zeros(15)), float),
            final_covariance=np.asarray(d.get("final_covariance", np.zeros((15, 15))), float),
            notes=list(d.get("notes", [])),
            accel_bias_noise_sigma_mps2=arr(a, "sigma_noise"),
            gyro_drift_noise_sigma_dps=arr(g, "sigma_noise"),
            accel_bias_mounting_sigma_mps2=(arr(a, "sigma_mounting") if "sigma_mounting" in a
                                            else np.zeros(3)),
            gyro_drift_mounting_sigma_dps=(arr(g, "sigma_mounting") if "sigma_mounting" in g
                                           else np.zeros(3)),
            bias_covariance=None if cov is None else np.asarray(cov, float),
            mounting=dict(d.get("mounting") or {}), convergence=dict(d.get("convergence") or {}),
            record=dict(d.get("record") or {}), warm_start=d.get("warm_start"),
            bias_kind=d.get("bias_kind") or APPARENT_BIAS, noise=dict(d.get("noise") or {}),
            data_checks=list(d.get("data_checks") or []), timing=dict(d.get("timing") or {}),
            model_applied=d.get("model_applied"))

    def summary_table(self) -> str:
        """Plain text: per axis, accel bias (m/s^2, mg), gyro drift (deg/s, deg/h) with the
        record's 1-sigma (noise + mounting) and its two parts."""
        what = (f"{self.n_states} states" if self.n_states else "biases of the full model")
        lines = [f"labkit calibration: {what}, {self.n_samples} samples,"
                 f" {self.duration_s:.2f} s at {self.nominal_rate_hz:g} Hz",
                 f"{self.bias_kind}; +- is 1 sigma",
                 f"{'axis':<5}{'accel bias m/s^2':>28}{'accel bias mg':>22}"
                 f"{'gyro drift deg/s':>26}{'gyro drift deg/h':>24}"]
        for i, ax in enumerate(AXES):
            a, sa = self.accel_bias_mps2[i], self.accel_bias_sigma_mps2[i]
            g, sg = self.gyro_drift_dps[i], self.gyro_drift_sigma_dps[i]
            lines.append(f"{ax:<5}{a:>+14.6f} +- {sa:<10.6f}{a / G_MG:>+10.4f} +- {sa / G_MG:<8.4f}"
                         f"{g:>+13.6f} +- {sg:<9.6f}{g * 3600:>+11.3f} +- {sg * 3600:<9.3f}")
        if self.n_states == 15:
            lines.append("1-sigma of this record = noise (filter) + mounting, in quadrature:")
            for i, ax in enumerate(AXES):
                lines.append(
                    f"  {ax}: accel {self.accel_bias_noise_sigma_mps2[i]:.2e} noise, "
                    f"{self.accel_bias_mounting_sigma_mps2[i]:.2e} mounting m/s^2; gyro "
                    f"{self.gyro_drift_noise_sigma_dps[i]:.2e} noise, "
                    f"{self.gyro_drift_mounting_sigma_dps[i]:.2e} mounting deg/s")
            m = self.mounting
            if m:
                lines.append(f"  mounting: tilt {m.get('tilt_sigma_deg', 0):g} deg, heading "
                             f"{m.get('heading_sigma_deg', 0):g} deg (1 sigma, "
                             f"{m.get('source', 'given')})")
        if self.n_states:          # a filter's result (a batch fit has no convergence)
            conv = ("not reached" if self.convergence_time_s is None
                    else f"{self.convergence_time_s:.2f} s")
            why = self.convergence.get("reason") if self.convergence else None
            lines.append(f"convergence: {conv}" + (f" ({why})" if why else ""))
        if self.warm_start:
            lines.append(f"warm start from {self.warm_start.get('source')}")
        if self.noise and self.n_states:
            n = self.noise
            white = ("measured from the records" if n.get("model") == "measured" else
                     f"ARW {n.get('arw_deg_rthr'):g} deg/sqrt(h), VRW {n.get('vrw_mps_rthr'):g} "
                     f"m/s/sqrt(h) ({(n.get('sources') or {}).get('arw_deg_rthr')})")
            lines.append(f"noise model {n.get('model')}: white noise {white}"
                         + (f" x {n['polled_factor']:.3g} (polled)"
                            if n.get("polled_factor", 1.0) != 1.0 else "")
                         + "; bias taken as constant over the record (no bias instability)")
        if self.model_applied:
            m = self.model_applied
            lines.append(f"{m['kind']}; model {m['model_file']}:")
            a, g = m["accel_bias"], m["gyro_drift"]
            for i, ax in enumerate(AXES):
                lines.append(f"  {ax}: accel {a['value'][i]:+.6f} +- {a['sigma'][i]:.6f} m/s^2, "
                             f"gyro {g['value'][i]:+.6f} +- {g['sigma'][i]:.6f} deg/s")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def comparison_table(cases: list[dict]) -> str:
    """Plain-text table of compare_integration's four cases (thesis table 4.5 in kind)."""
    keys = ("height_m", "v_n_mps", "v_e_mps", "v_d_mps", "roll_deg", "pitch_deg", "yaw_deg",
            "position_error_m")
    head = f"{'case':<5}{'method':<36}" + "".join(f"{k:>18}" for k in keys)
    rows = [head]
    for c in cases:
        e = c["errors"]
        rows.append(f"{c['case']:<5}{c['label']:<36}" + "".join(f"{e[k]:>18.6g}" for k in keys))
    return "\n".join(rows)
