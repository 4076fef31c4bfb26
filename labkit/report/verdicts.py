"""The verdict rule, one for the report, `labkit history` and the end of a run: an estimate
passes or fails against absolute limits only (mg, deg/h: the station's per unit, else the data
sheet's); the thesis's percentage of the mean is shown, and never decides. Then, per quantity
(accel_bias or gyro_drift) over the calibrations of one unit:

Per axis j, over m mountings with values x_i (a mounting measured twice counts by its mean),
record sigma u_i (noise + mounting) and predicted spread s_i (record sigma + in-run wander):

    bound                 each estimate's |x_i| against the bound B (accel_bias_mg,
                          gyro_drift_deg_h): pass when |x_i| + 2 u_i <= B, fail when
                          |x_i| - 2 u_i > B, inconclusive between (2: the usual coverage
                          factor); one calibration alone is judged by this (`judge_result`)
    repeatability         the largest deviation d = max_i |x_i - mean| against the limit L
                          (*_repeatability_*, absent: B) the same way, with u_d the 1-sigma of
                          x_i - mean from the estimates' record sigmas
    thesis %              100 d / |mean| against 15 % (accelerometers) or 10 % (gyros):
                          information. Where |mean| >= 3 x its spread (the larger of the
                          observed standard deviation and the RMS predicted spread) the reading
                          says how the deviation compares with it; nearer zero a percentage of
                          the mean measures nothing and no reading is given
    outlier (m >= 3)      mounting i is tested against the mean of the others:
                          z_i = |x_i - mean_-i| / sqrt(s_i^2 + sum_{k != i} s_k^2 / (m - 1)^2);
                          the largest z_i beyond k = 3 is flagged and the test repeats on the
                          rest while three or more remain. Outliers are a minority: when more
                          than (m - 1) // 2 would be flagged, or the two mountings left disagree,
                          the scatter is general, not one mounting's, and nothing is flagged
    spread                the observed standard deviation across mountings against the RMS
                          record sigma and the RMS predicted spread: (m - 1) sd^2 / sigma^2 is
                          chi-square with m - 1 degrees of freedom if that sigma is the whole
                          story; p < 0.01 says it is not
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from labkit.core.units import MG_MPS2, S_PER_H

COVERAGE = 2.0            # expanded uncertainty for a conformity decision (about 95 %)
MEANINGFUL_MEAN = 3.0     # a % of the mean decides only when |mean| >= this x the spread
SPREAD_P = 0.01           # a spread a sigma explains with p below this is not explained by it
AXES = ("x", "y", "z")
_ORDER = {"pass": 0, "information": 0, "inconclusive": 1, "fail": 2}


def conformity(value: float, u: float, limit: float) -> str:
    """pass / inconclusive / fail of |value| <= limit with its 1-sigma u (guard band 2 u)."""
    v = abs(value)
    if v + COVERAGE * u <= limit:
        return "pass"
    return "fail" if v - COVERAGE * u > limit else "inconclusive"


def worst(verdicts) -> str:
    vs = [v for v in verdicts if v in _ORDER]
    return max(vs, key=_ORDER.get) if vs else "pass"


def deviation_sigma(u: np.ndarray) -> np.ndarray:
    """1-sigma of x_i - mean from independent u_i: u_i^2 (1 - 2/m) + sum_k u_k^2 / m^2."""
    m = len(u)
    return np.sqrt(u ** 2 * (1 - 2 / m) + (u ** 2).sum(axis=0) / m ** 2)


def _loo_z(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """|x_i - mean of the others| over its combined sigma, for one axis."""
    m = len(x)
    rest_mean = (x.sum() - x) / (m - 1)
    rest_var = ((s ** 2).sum() - s ** 2) / (m - 1) ** 2
    return np.abs(x - rest_mean) / np.sqrt(s ** 2 + rest_var)


def outliers(x: np.ndarray, s: np.ndarray, k: float = 3.0) -> tuple[list[int], float | None]:
    """Indices flagged on one axis by the module's leave-one-out test, and the largest z of the
    first round (None with fewer than three mountings)."""
    idx = list(range(len(x)))
    if len(idx) < 3:
        return [], None
    most = (len(idx) - 1) // 2
    flagged, first = [], None
    while len(idx) >= 3:
        z = _loo_z(x[idx], s[idx])
        first = float(z.max()) if first is None else first
        j = int(np.argmax(z))
        if z[j] <= k:
            return flagged, first
        if len(flagged) == most:
            return [], first                        # more than a minority: general scatter
        flagged.append(idx.pop(j))
    a, b = idx                                      # two left: do they agree?
    agree = abs(x[a] - x[b]) <= k * math.hypot(s[a], s[b])
    return (flagged if agree else []), first


def spread_comparison(sd: float, m: int, sigma_record: float, sigma_predicted: float | None,
                      unit: str) -> dict:
    """How the observed spread across m mountings compares with the two sigmas."""
    dof = m - 1

    def p_of(sigma):
        if sigma is None or not sigma > 0 or not np.isfinite(sd):
            return None
        return float(sps.chi2.sf(dof * sd ** 2 / sigma ** 2, dof))

    p_rec, p_pred = p_of(sigma_record), p_of(sigma_predicted)
    if p_rec is None:
        words = "no spread (one mounting)"
    elif p_rec >= SPREAD_P:
        words = "within what the record sigma explains"
    elif p_pred is None:
        words = "larger than the record sigma explains (no Allan deviation to predict wander)"
    elif p_pred >= SPREAD_P:
        words = ("larger than the record sigma explains; within the spread predicted with the "
                 "in-run wander")
    else:
        excess = math.sqrt(max(sd ** 2 - sigma_predicted ** 2, 0.0))
        words = (f"larger than both: turn-on or remount scatter of about {excess:.2g} {unit} "
                 "beyond the predicted spread")
    return {"observed": sd, "record_sigma": sigma_record, "predicted": sigma_predicted,
            "ratio_record": sd / sigma_record if p_rec is not None else None,
            "ratio_predicted": (sd / sigma_predicted if p_pred is not None else None),
            "p_record": p_rec, "p_predicted": p_pred, "words": words}


def axis_verdict(x, u, limit, bound, pct_limit, k_outlier, s) -> dict:
    """Everything decided on one axis; inputs per mounting (x, u, s) and the limits in the
    quantity's unit (m/s^2 or deg/s)."""
    m = len(x)
    mean = float(x.mean())
    sd = float(x.std(ddof=1)) if m > 1 else math.nan
    dev = np.abs(x - mean)
    u_dev = deviation_sigma(u) if m > 1 else np.full(m, math.nan)
    i = int(np.argmax(dev))
    out = {"mean": mean, "std": sd}
    bound_v = [conformity(xi, ui, bound) for xi, ui in zip(x, u)]
    if m < 2:
        out.update(verdict="single mounting", absolute="single mounting", percent="information",
                   bound=worst(bound_v), bound_per_mounting=bound_v, pct_meaningful=False,
                   pct_reading=None, flagged=[], z_first=None, max_deviation=math.nan,
                   max_deviation_pct=None)
        return out
    absolute = conformity(dev[i], u_dev[i], limit)
    spread = max(sd, float(np.sqrt(np.mean(s ** 2))))
    meaningful = abs(mean) >= MEANINGFUL_MEAN * spread
    pct = 100.0 * dev[i] / abs(mean) if mean != 0 else math.inf
    reading = (conformity(dev[i], u_dev[i], pct_limit / 100.0 * abs(mean)) if meaningful
               else None)
    flagged, z_first = outliers(x, s, k_outlier)
    out.update(absolute=absolute, percent="information", pct_meaningful=bool(meaningful),
               pct_reading=reading, bound=worst(bound_v), bound_per_mounting=bound_v,
               verdict=worst([absolute, worst(bound_v)]), flagged=flagged,
               z_first=z_first, max_deviation=float(dev[i]), max_deviation_sigma=float(u_dev[i]),
               max_deviation_pct=float(pct), deviation=(x - mean).tolist(),
               deviation_pct=(100.0 * (x - mean) / abs(mean)).tolist() if mean else [None] * m)
    return out


# --- one calibration against the unit's pass limits (the end of a run, `labkit history`) -------
QUANTITY_WORDS = {"accel_bias": "accel bias", "gyro_drift": "gyro drift"}
# registry / result unit -> the limits' unit: m/s^2 -> mg, deg/s -> deg/h
TO_LIMIT_UNIT = {"accel_bias": ("mg", 1.0 / MG_MPS2), "gyro_drift": ("deg/h", S_PER_H)}


@dataclass(frozen=True)
class EstimateVerdict:
    """One estimate against its bound, in the bound's unit (mg, deg/h)."""

    name: str                        # accel_bias_x ...
    value: float
    sigma: float
    bound: float
    unit: str
    verdict: str                     # pass | inconclusive | fail

    def text(self) -> str:
        return (f"{self.name} {self.value:+.4g} +- {self.sigma:.2g} {self.unit} against "
                f"+-{self.bound:g} {self.unit}: {self.verdict}")


@dataclass(frozen=True)
class ResultVerdict:
    """A calibration result against a unit's pass limits: `verdict` is the worst estimate's."""

    verdict: str                     # pass | inconclusive | fail
    estimates: tuple[EstimateVerdict, ...]
    limits_source: str

    def summary(self) -> str:
        """One line: 'pass: every estimate within its bound (accel bias 12 mg, gyro drift 3600
        deg/h; data sheet)', or the estimates that are not."""
        bounds = ", ".join(f"{QUANTITY_WORDS[q]} {b:g} {u}" for q, b, u in self._bounds())
        if self.verdict == "pass":
            return f"pass: every estimate within its bound ({bounds}; {self.limits_source})"
        off = [e.text() for e in self.estimates if e.verdict != "pass"]
        return f"{self.verdict}: " + "; ".join(off) + f" ({self.limits_source})"

    def lines(self) -> list[str]:
        return [e.text() for e in self.estimates]

    def _bounds(self):
        seen = {}
        for e in self.estimates:
            seen.setdefault(e.name.rsplit("_", 1)[0], (e.bound, e.unit))
        return [(q, b, u) for q, (b, u) in seen.items()]


def judge_result(result, limits, limits_source: str = "station") -> ResultVerdict:
    """One calibration result (a labkit.calib.result.CalibResult, or its JSON dict as `labkit
    calibrate --json` prints it) against `limits` (a station's PassLimits for the unit:
    `station.pass_limits(serial)`): each accel_bias / gyro_drift estimate by `conformity`
    against its bound, the rule the report and the history use."""
    doc = result if isinstance(result, dict) else result.to_json_dict()
    out = []
    for q, (unit, k) in TO_LIMIT_UNIT.items():
        value, sigma = np.asarray(doc[q]["value"], float), np.asarray(doc[q]["sigma"], float)
        bound = float(limits.bound(q))
        for ax, x, u in zip(AXES, value * k, sigma * k):
            out.append(EstimateVerdict(f"{q}_{ax}", float(x), float(u), bound, unit,
                                       conformity(float(x), float(u), bound)))
    return ResultVerdict(worst(e.verdict for e in out), tuple(out), limits_source)
