"""Repeatability of the biases and drifts of one IMU across mountings, its variance components,
and the 20 Hz versus 133 Hz comparison.

Input is one `Estimate` per session (a turn-on of the unit). Sessions are grouped by IMU serial,
test type and nominal rate; inside a group, sessions sharing a mounting id are turn-ons of one
mounting, and a mounting counts by its mean (so one measured twice does not weigh double). Two
numbers go with each estimate and are not to be mixed:

    sigma (record)      the 1-sigma of this record's estimate: filter noise and the mounting
                        term; what the estimate of the bias during this record is worth
    spread (predicted)  the scatter to expect between estimates from separate turn-ons and
                        mountings: the record sigma and the in-run wander (the non-white part
                        of the Allan floor, labkit.report.allan.in_run_wander) in quadrature;
                        across a group the wander is pooled over its records

Verdicts, outliers and the spread comparison are labkit.report.verdicts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats as sps

from labkit.core.errors import ConfigError
from labkit.core.station import PassLimits
from labkit.core.units import MG_MPS2, S_PER_H
from labkit.report import verdicts as V

AXES = ("x", "y", "z")
QUANTITIES = ("accel_bias", "gyro_drift")
UNITS = {"accel_bias": "m/s^2", "gyro_drift": "deg/s"}
USER_UNITS = {"accel_bias": ("mg", 1.0 / MG_MPS2), "gyro_drift": ("deg/h", S_PER_H)}


@dataclass(frozen=True)
class RepeatabilityLimits:
    """How the report judges. The pass limits are absolute and per unit (the station's
    `imu.pass_limits`, else the data sheet); the thesis's percentages (15 % accelerometer biases,
    10 % gyro drifts of the mean) are information (labkit.report.verdicts)."""

    accel_bias_pct: float = 15.0
    gyro_drift_pct: float = 10.0
    outlier_k: float = 3.0                # leave-one-out test, labkit.report.verdicts
    ci_level: float = 0.95                # confidence level of the variance components

    def __post_init__(self):
        for name in ("accel_bias_pct", "gyro_drift_pct", "outlier_k"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ConfigError("report limits", None, name, f"must be a number > 0, got {v!r}")
        v = self.ci_level
        if not (isinstance(v, (int, float)) and 0 < v < 1):
            raise ConfigError("report limits", None, "ci_level", f"must be in (0, 1), got {v!r}")

    def pct(self, quantity: str) -> float:
        return self.accel_bias_pct if quantity == "accel_bias" else self.gyro_drift_pct


@dataclass
class Estimate:
    """The calibration of one session, as the statistics need it. Units m/s^2 and deg/s.

    *_sigma: the record sigma (noise + mounting); *_sigma_noise / *_sigma_mounting its parts;
    *_spread: the predicted spread between turn-ons (None without an Allan deviation)."""

    session: str
    imu_serial: object
    mounting_id: str
    test_type: str                     # "static" or e.g. "yaw 6 deg/s"
    rate_hz: float                     # nominal
    accel_bias: np.ndarray             # (3,) m/s^2
    accel_bias_sigma: np.ndarray
    gyro_drift: np.ndarray             # (3,) deg/s
    gyro_drift_sigma: np.ndarray
    convergence_time_s: float | None = None
    final_nav_error: dict | None = None
    final_nav_sigma: dict | None = None
    start_utc: str = ""
    # in-run bias instability from the Allan deviation: {"accel_bias": (3,), ..._ci: (3, 2)}
    bias_instability: dict = field(default_factory=dict)
    accel_bias_sigma_noise: np.ndarray | None = None
    gyro_drift_sigma_noise: np.ndarray | None = None
    accel_bias_sigma_mounting: np.ndarray | None = None
    gyro_drift_sigma_mounting: np.ndarray | None = None
    accel_bias_spread: np.ndarray | None = None
    gyro_drift_spread: np.ndarray | None = None
    pass_limits: PassLimits | None = None
    limits_source: str = "data sheet"

    def value(self, q: str) -> np.ndarray:
        return np.asarray(getattr(self, q), float)

    def sigma(self, q: str) -> np.ndarray:
        return np.asarray(getattr(self, q + "_sigma"), float)

    def sigma_noise(self, q: str) -> np.ndarray:
        v = getattr(self, q + "_sigma_noise")
        return self.sigma(q) if v is None else np.asarray(v, float)

    def sigma_mounting(self, q: str) -> np.ndarray:
        v = getattr(self, q + "_sigma_mounting")
        return np.zeros(3) if v is None else np.asarray(v, float)

    def spread(self, q: str) -> np.ndarray | None:
        v = getattr(self, q + "_spread")
        return None if v is None else np.asarray(v, float)

    @property
    def group_key(self) -> tuple:
        return ("unknown" if self.imu_serial is None else str(self.imu_serial), self.test_type,
                float(self.rate_hz))


def group_label(key: tuple) -> str:
    serial, test, rate = key
    return f"IMU SN {serial} / {test} / {rate:g} Hz"


def group_estimates(estimates: list[Estimate]) -> dict[tuple, list[Estimate]]:
    groups: dict[tuple, list[Estimate]] = {}
    for e in estimates:
        groups.setdefault(e.group_key, []).append(e)
    return groups


def _by_mounting(ests: list[Estimate]) -> dict[str, list[Estimate]]:
    out: dict[str, list[Estimate]] = {}
    for e in ests:
        out.setdefault(e.mounting_id, []).append(e)
    return out


# --- repeatability across mountings ----------------------------------------------------------
def pooled_wander2(ests: list[Estimate], q: str) -> np.ndarray | None:
    """The in-run wander's variance per axis pooled over a group's records: the wander is the
    unit's, and one record's Allan floor is a noisy reading of it (a few degrees of freedom at
    its longest averaging times). None unless every record has one."""
    spreads = [e.spread(q) for e in ests]
    if not ests or any(sp is None for sp in spreads):
        return None
    own = [sp ** 2 - e.sigma_noise(q) ** 2 - e.sigma_mounting(q) ** 2
           for sp, e in zip(spreads, ests)]
    return np.maximum(np.mean(own, axis=0), 0.0)


def _mounting_numbers(mounts: list[Estimate], q: str, wander2: np.ndarray | None):
    """A mounting's value, record sigma, sigma parts and predicted spread: n turn-ons of one
    mounting average their noise and wander, not their (shared) mounting term."""
    n = len(mounts)
    val = np.mean([e.value(q) for e in mounts], axis=0)
    noise2 = np.mean([e.sigma_noise(q) ** 2 for e in mounts], axis=0) / n
    mount2 = np.mean([e.sigma_mounting(q) ** 2 for e in mounts], axis=0)
    spread = None if wander2 is None else np.sqrt(noise2 + wander2 / n + mount2)
    return val, np.sqrt(noise2 + mount2), np.sqrt(noise2), np.sqrt(mount2), spread


def group_pass_limits(ests: list[Estimate]) -> tuple[PassLimits, str]:
    """The limits of the group's unit: the newest session's station says (by serial)."""
    with_limits = [e for e in ests if e.pass_limits is not None]
    if not with_limits:
        return PassLimits(), "data sheet"
    newest = max(with_limits, key=lambda e: e.start_utc or "")
    return newest.pass_limits, newest.limits_source


def repeatability(ests: list[Estimate], quantity: str, limits: RepeatabilityLimits) -> dict:
    """Statistics and verdict of one quantity over the mountings of one group."""
    mounts = _by_mounting(ests)
    ids = list(mounts)
    m = len(ids)
    wander2 = pooled_wander2(ests, quantity)
    nums = [_mounting_numbers(mounts[k], quantity, wander2) for k in ids]
    vals = np.array([x[0] for x in nums])
    sig = np.array([x[1] for x in nums])
    spreads = [x[4] for x in nums]
    have_spread = all(sp is not None for sp in spreads)
    spread = np.array(spreads) if have_spread else sig
    user_unit, to_user = USER_UNITS[quantity]
    plim, source = group_pass_limits(ests)
    limit = plim.repeatability(quantity) / to_user
    bound = plim.bound(quantity) / to_user
    axes = [V.axis_verdict(vals[:, j], sig[:, j], limit, bound, limits.pct(quantity),
                           limits.outlier_k, spread[:, j]) for j in range(3)]
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    spread_cmp = [V.spread_comparison(a["std"], m, rms(sig[:, j]),
                                      rms(spread[:, j]) if have_spread else None,
                                      UNITS[quantity]) if m > 1 else None
                  for j, a in enumerate(axes)]
    mountings = []
    for i, k in enumerate(ids):
        flagged_axes = [AXES[j] for j in range(3) if i in axes[j]["flagged"]]
        reasons = ([f"differs from the mean of the other mountings by more than "
                    f"{limits.outlier_k:g} x the combined predicted spread on "
                    + ", ".join(flagged_axes)] if flagged_axes else [])
        mountings.append({
            "mounting_id": k, "sessions": [e.session for e in mounts[k]],
            "value": vals[i].tolist(), "sigma": sig[i].tolist(),
            "sigma_noise": nums[i][2].tolist(), "sigma_mounting": nums[i][3].tolist(),
            "spread": None if spreads[i] is None else spreads[i].tolist(),
            "deviation": [a["deviation"][i] if m > 1 else None for a in axes],
            "deviation_pct": [a["deviation_pct"][i] if m > 1 else None for a in axes],
            "within_bound": [a["bound_per_mounting"][i] for a in axes],
            "outlier": bool(flagged_axes), "reasons": reasons})
    verdict = ("single mounting" if m < 2 else V.worst(a["verdict"] for a in axes))
    return {"quantity": quantity, "unit": UNITS[quantity], "n_mountings": m,
            "n_sessions": len(ests), "mean": [a["mean"] for a in axes],
            "std": [a["std"] for a in axes],
            "max_deviation": [a["max_deviation"] for a in axes],
            "max_deviation_pct": [a["max_deviation_pct"] for a in axes],
            "limit": limit, "limit_user": plim.repeatability(quantity), "bound": bound,
            "bound_user": plim.bound(quantity), "user_unit": user_unit, "to_user": to_user,
            "limits_source": source, "limit_pct": limits.pct(quantity),
            "pct_meaningful": [a["pct_meaningful"] for a in axes],
            "pct_reading": [a["pct_reading"] for a in axes],
            "axis_absolute": [a["absolute"] for a in axes],
            "axis_percent": [a["percent"] for a in axes],
            "axis_bound": [a["bound"] for a in axes],
            "axis_verdict": [a["verdict"] for a in axes],
            "axis_pass": [{"pass": True, "fail": False}.get(a["verdict"]) for a in axes],
            "outlier_z": [a["z_first"] for a in axes],
            "spread": spread_cmp, "spread_predicted": have_spread,
            "wander": None if wander2 is None else np.sqrt(wander2).tolist(),
            "verdict": verdict, "pass": {"pass": True, "fail": False}.get(verdict),
            "mountings": mountings}


# --- variance components ---------------------------------------------------------------------
def _chi2_interval(ms: float, dof: float, level: float) -> tuple[float, float]:
    """Confidence interval of a variance from its mean square with dof degrees of freedom."""
    if not (dof > 0 and np.isfinite(ms)):
        return (math.nan, math.nan)
    a = (1 - level) / 2
    return (dof * ms / sps.chi2.ppf(1 - a, dof), dof * ms / sps.chi2.ppf(a, dof))


def _component(var: float, ci_var: tuple, note: str = "") -> dict:
    """Variance and its interval, reported as standard deviations (clipped at 0)."""
    sd = math.sqrt(max(var, 0.0)) if np.isfinite(var) else None
    lo, hi = ci_var
    ci = [math.sqrt(max(lo, 0.0)) if np.isfinite(lo) else None,
          math.sqrt(max(hi, 0.0)) if np.isfinite(hi) else None]
    return {"std": sd, "ci": ci, "note": note}


def variance_components(ests: list[Estimate], quantity: str, level: float = 0.95) -> dict:
    """Split one quantity's scatter in a group into nested components, per axis.

    estimation   the filter's own (noise) 1-sigma (mean variance over the sessions): the floor
    mounting     the stated mounting term (shared by the turn-ons of one mounting, new with each
                 mounting: part of the remount component, shown for comparison)
    in-run       bias instability from the Allan deviation floor of each record (RMS over records)
    wander       the non-white part of that floor, pooled over the records: what the predicted
                 spread adds to the record sigma
    turn-on      one-way nested ANOVA within mountings:  MS_w = sum (x_ij - xbar_i)^2 / (N - m),
                 sigma_t^2 = MS_w - sigma_est^2; needs a mounting with >= 2 sessions
    remount      MS_b = sum n_i (xbar_i - xbar)^2 / (m - 1), n0 = (N - sum n_i^2 / N) / (m - 1),
                 sigma_r^2 = (MS_b - MS_w) / n0, interval by Satterthwaite's degrees of freedom;
                 with one session per mounting, turn-on and remount are not separable and the
                 component is MS_b - sigma_est^2 (labelled so)
    """
    mounts = _by_mounting(ests)
    groups = [np.array([e.value(quantity) for e in v]) for v in mounts.values()]
    n_i = np.array([len(g) for g in groups])
    N, m = int(n_i.sum()), len(groups)
    sig2 = np.array([e.sigma_noise(quantity) ** 2 for e in ests]).mean(axis=0)
    mount = np.sqrt(np.array([e.sigma_mounting(quantity) ** 2 for e in ests]).mean(axis=0))
    wander2 = pooled_wander2(ests, quantity)
    grand = np.concatenate(groups).mean(axis=0)
    dof_w, dof_b = N - m, m - 1
    ss_w = sum(((g - g.mean(axis=0)) ** 2).sum(axis=0) for g in groups)
    ss_b = sum(len(g) * (g.mean(axis=0) - grand) ** 2 for g in groups)
    n0 = (N - (n_i ** 2).sum() / N) / dof_b if dof_b > 0 else math.nan
    axes = []
    for j in range(3):
        est = _component(sig2[j], (sig2[j], sig2[j]), "filter 1-sigma")
        mnt = {"std": float(mount[j]), "ci": [None, None],
               "note": "stated tilt and heading sigma x g or rate (part of remount)"}
        bi = [e.bias_instability.get(quantity) for e in ests]
        bi_ci = [e.bias_instability.get(quantity + "_ci") for e in ests]
        if all(b is not None for b in bi):
            b = np.array([v[j] for v in bi], float)
            c = np.array([v[j] for v in bi_ci], float) if all(c is not None for c in bi_ci) else None
            in_run = {"std": float(np.sqrt(np.mean(b ** 2))),
                      "ci": (np.sqrt(np.mean(c ** 2, axis=0)).tolist() if c is not None
                             else [None, None]),
                      "note": "Allan deviation floor / 0.664 (RMS over records)"}
            if not all(e.bias_instability.get(quantity + "_floor", True) for e in ests):
                in_run["note"] += "; an upper bound: a record too short to show the floor"
        else:
            in_run = {"std": None, "ci": [None, None], "note": "no Allan deviation"}
        if dof_w > 0:
            ms_w = ss_w[j] / dof_w
            lo, hi = _chi2_interval(ms_w, dof_w, level)
            turn_on = _component(ms_w - sig2[j], (lo - sig2[j], hi - sig2[j]),
                                 f"{dof_w} degrees of freedom")
        else:
            ms_w = math.nan
            turn_on = {"std": None, "ci": [None, None],
                       "note": "needs two or more sessions of one mounting"}
        if dof_b > 0:
            ms_b = ss_b[j] / dof_b
            if dof_w > 0:
                var_r = (ms_b - ms_w) / n0
                # Satterthwaite: the variance of a difference of mean squares
                nu = ((ms_b - ms_w) ** 2 / (ms_b ** 2 / dof_b + ms_w ** 2 / dof_w)
                      if ms_b > ms_w else math.nan)
                ci = _chi2_interval(var_r, nu, level) if np.isfinite(nu) else (0.0, math.nan)
                remount = _component(var_r, ci, f"Satterthwaite {nu:.1f} degrees of freedom"
                                     if np.isfinite(nu) else "remount scatter below turn-on")
            else:
                lo, hi = _chi2_interval(ms_b, dof_b, level)
                remount = _component(ms_b - sig2[j], (lo - sig2[j], hi - sig2[j]),
                                     "includes turn-on: one session per mounting; "
                                     f"{dof_b} degrees of freedom")
        else:
            remount = {"std": None, "ci": [None, None], "note": "needs two or more mountings"}
        wander = ({"std": float(math.sqrt(wander2[j])), "ci": [None, None],
                   "note": "Allan floor less the white noise there, pooled over the records"}
                  if wander2 is not None else
                  {"std": None, "ci": [None, None], "note": "no Allan deviation"})
        axes.append({"axis": AXES[j], "estimation": est, "mounting": mnt, "in_run": in_run,
                     "wander": wander,
                     "turn_on": turn_on, "remount": remount})
    return {"quantity": quantity, "unit": UNITS[quantity], "n_sessions": N, "n_mountings": m,
            "ci_level": level, "axes": axes,
            "turn_on_separable": dof_w > 0}


# --- 20 Hz versus 133 Hz ---------------------------------------------------------------------
TABLE_42_KEYS = ("height_m", "v_n_mps", "v_e_mps", "v_d_mps", "roll_deg", "pitch_deg", "yaw_deg")


def rate_comparison(estimates: list[Estimate]) -> list[dict]:
    """Per IMU serial and test type with more than one rate: per rate, the mean over sessions of
    |final navigation error| and final 1-sigma per state (thesis table 4.2 in kind), of the
    convergence time and of the bias 1-sigma."""
    by: dict[tuple, dict[float, list[Estimate]]] = {}
    for e in estimates:
        by.setdefault((e.group_key[0], e.test_type), {}).setdefault(float(e.rate_hz), []).append(e)
    out = []
    for (serial, test), rates in sorted(by.items()):
        if len(rates) < 2:
            continue
        rows = []
        for rate, ests in sorted(rates.items()):
            err = {k: _mean_or_none([abs(e.final_nav_error[k]) for e in ests
                                     if e.final_nav_error and e.final_nav_error.get(k) is not None])
                   for k in TABLE_42_KEYS}
            sd = {k: _mean_or_none([e.final_nav_sigma[k] for e in ests
                                    if e.final_nav_sigma and e.final_nav_sigma.get(k) is not None])
                  for k in TABLE_42_KEYS}
            conv = [e.convergence_time_s for e in ests]
            rows.append({"rate_hz": rate, "n_sessions": len(ests), "final_abs_error": err,
                         "final_sigma": sd,
                         "convergence_time_s": _mean_or_none([c for c in conv if c is not None]),
                         "not_converged": sum(c is None for c in conv),
                         "accel_bias_sigma": np.mean([e.accel_bias_sigma for e in ests],
                                                     axis=0).tolist(),
                         "gyro_drift_sigma": np.mean([e.gyro_drift_sigma for e in ests],
                                                     axis=0).tolist()})
        out.append({"imu_serial": serial, "test_type": test, "rows": rows})
    return out


def _mean_or_none(v):
    return float(np.mean(v)) if len(v) else None


def analyse(estimates: list[Estimate], limits: RepeatabilityLimits = RepeatabilityLimits()) -> dict:
    """Everything across sessions: per group repeatability and variance components, and the
    rate comparison."""
    groups = []
    for key, ests in sorted(group_estimates(estimates).items()):
        groups.append({
            "key": {"imu_serial": key[0], "test_type": key[1], "rate_hz": key[2]},
            "label": group_label(key), "sessions": [e.session for e in ests],
            "repeatability": {q: repeatability(ests, q, limits) for q in QUANTITIES},
            "variance": {q: variance_components(ests, q, limits.ci_level) for q in QUANTITIES},
        })
    return {"limits": {"accel_bias_pct": limits.accel_bias_pct,
                       "gyro_drift_pct": limits.gyro_drift_pct,
                       "outlier_k": limits.outlier_k, "ci_level": limits.ci_level,
                       "coverage": V.COVERAGE, "meaningful_mean": V.MEANINGFUL_MEAN},
            "groups": groups, "rate_comparison": rate_comparison(estimates)}
