"""The report's full-model section: per unit, every estimated parameter of each session with its
1-sigma (and the simulator's truth when there is one), the repeatability across mountings per
parameter, and per session the record-mean residuals before and after compensation, by
position and by outer rate.

Repeatability per parameter: the inverse-variance weighted mean over the sessions and the
scatter ratio r = sqrt(chi2 / (n - 1)), chi2 = sum ((x_i - mean) / sigma_i)^2. With sigmas that
describe the sessions' errors and a parameter that does not change between mountings, chi2 follows
a chi-square law with n - 1 degrees of freedom: r above sqrt(chi2_(n-1, 0.99) / (n - 1)) says
the parameter moves between mountings by more than its sigma explains (a mounting angle does,
by design; a scale factor should not)."""
from __future__ import annotations

import math

import numpy as np
from scipy import stats

from labkit.calib import fullmodel as fm
from labkit.calib.fullmodel_result import USER_UNITS

CONSISTENT_QUANTILE = 0.99
ACCEL_USER = (1e3 / 9.80665, "mg")            # m/s^2 -> mg
GYRO_USER = (3600.0, "deg/h")                 # deg/s -> deg/h


def _estimates(doc: dict) -> dict:
    """name -> (value, sigma) in user units, for the estimated parameters of a batch document."""
    b = doc["batch"]
    est = set(b["correlation"]["names"])
    out = {}
    for g, (_, _, labels) in fm.GROUPS.items():
        key = USER_UNITS[g][2]
        for j, lab in enumerate(labels):
            name = f"{g}.{lab}"
            if name in est:
                out[name] = (float(b[key]["value"][j]), float(b[key]["sigma"][j]))
    return out


def _truth_user(truth_si) -> dict | None:
    if truth_si is None:
        return None
    out = {}
    for g, (_, _, labels) in fm.GROUPS.items():
        k = USER_UNITS[g][0]
        for j, lab in enumerate(labels):
            out[f"{g}.{lab}"] = float(truth_si[fm.group_slice(g)][j] * k)
    return out


def parameter_table(sessions: list[dict]) -> dict:
    """One unit's sessions (each with "full_model" and optional "_full_truth") -> rows."""
    per = [(_estimates(s["full_model"]), _truth_user(s.get("_full_truth"))) for s in sessions]
    names = [n for n in fm.NAMES if any(n in e for e, _ in per)]
    rows = []
    for name in names:
        g = name.split(".")[0]
        cells, vals, sigs = [], [], []
        for est, truth in per:
            if name not in est:
                cells.append(None)
                continue
            v, sd = est[name]
            t = truth.get(name) if truth else None
            cells.append({"value": v, "sigma": sd, "truth": t,
                          "z": (v - t) / sd if t is not None and sd > 0 else None})
            if sd > 0:
                vals.append(v)
                sigs.append(sd)
        rep = repeatability(np.array(vals), np.array(sigs))
        rows.append({"name": name, "group": g, "unit": USER_UNITS[g][1], "cells": cells, **rep})
    return {"sessions": [{"id": s["id"], "mounting_id": s["mounting_id"],
                          "procedure_name": s["procedure_name"]} for s in sessions],
            "rows": rows}


def repeatability(values: np.ndarray, sigmas: np.ndarray) -> dict:
    n = values.size
    if n == 0:
        return {"n": 0, "mean": None, "mean_sigma": None, "std": None, "ratio": None,
                "ratio_limit": None, "consistent": None}
    w = 1.0 / sigmas ** 2
    mean = float(np.sum(w * values) / np.sum(w))
    out = {"n": int(n), "mean": mean, "mean_sigma": float(1.0 / math.sqrt(np.sum(w))),
           "std": float(np.std(values, ddof=1)) if n > 1 else None,
           "ratio": None, "ratio_limit": None, "consistent": None}
    if n > 1:
        chi2 = float(np.sum(((values - mean) / sigmas) ** 2))
        limit = math.sqrt(stats.chi2.ppf(CONSISTENT_QUANTILE, n - 1) / (n - 1))
        out.update(ratio=math.sqrt(chi2 / (n - 1)), ratio_limit=limit,
                   consistent=bool(math.sqrt(chi2 / (n - 1)) <= limit))
    return out


def residual_rows(doc: dict) -> dict:
    """Per record and per outer rate, the record-mean error before (nominal model) and after
    (the batch model) compensation, accel in mg and gyro in deg/h."""
    rec = doc["records"]
    before = np.asarray(rec["residual_before"], float)
    after = np.asarray(rec["residual_after"], float)
    scale = np.array([ACCEL_USER[0]] * 3 + [GYRO_USER[0]] * 3)
    before, after = before * scale, after * scale
    rates = np.asarray(rec["outer_rate_dps"], float)
    rows = [{"label": lab, "angles_deg": list(map(float, a)), "outer_rate_dps": float(r),
             "before": list(map(float, b)), "after": list(map(float, f))}
            for lab, a, r, b, f in zip(rec["labels"], rec["angles_deg"], rates, before, after)]
    by_rate = []
    for r in sorted(set(np.round(np.abs(rates), 3).tolist())):
        sel = np.round(np.abs(rates), 3) == r
        by_rate.append({"abs_outer_rate_dps": r, "n": int(sel.sum()),
                        "rms_before": np.sqrt(np.mean(before[sel] ** 2, axis=0)).tolist(),
                        "rms_after": np.sqrt(np.mean(after[sel] ** 2, axis=0)).tolist()})
    return {"records": rows, "by_rate": by_rate, "units": {"accel": ACCEL_USER[1],
                                                           "gyro": GYRO_USER[1]},
            "rms_before": np.sqrt(np.mean(before ** 2, axis=0)).tolist(),
            "rms_after": np.sqrt(np.mean(after ** 2, axis=0)).tolist()}


def full_model_section(sessions: list[dict]) -> dict | None:
    """The section's document, or None when no session carries a full model."""
    with_model = [s for s in sessions if s.get("full_model")]
    if not with_model:
        return None
    units: dict = {}
    for s in with_model:
        units.setdefault(s["imu_serial"], []).append(s)
        s["full_model_residuals"] = residual_rows(s["full_model"])
        ag = s["full_model"].get("agreement") or {}
        s["full_model_summary"] = {
            "rule": s["full_model"]["rule"], "groups": s["full_model"]["groups"],
            "condition": s["full_model"]["condition"],
            "agreement_max_abs_z": ag.get("max_abs_z"), "chi2": s["full_model"]["batch"]["chi2"],
            "dof": s["full_model"]["batch"]["dof"]}
    return {"units": [{"imu_serial": serial, **parameter_table(ss)}
                      for serial, ss in units.items()],
            "consistent_quantile": CONSISTENT_QUANTILE}
