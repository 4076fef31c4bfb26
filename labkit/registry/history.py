"""`labkit history SERIAL`: every current calibration of one unit over time, per estimate its
trend, its verdict and its aging rate, and the sessions behind it; HTML + CSV/JSON + PNG/SVG.

Series: results of one test type at one nominal rate (as the repeatability report groups
them), since a 20 Hz polled and a 133 Hz stream calibration differ by more than aging.
Verdicts follow the report's rule (labkit.report.verdicts): an estimate passes or fails against
absolute limits only, each calibration's value against its bound and the series' largest
deviation from its mean against the repeatability limit; the thesis's percentage of the mean is
information. Limits: `--limit NAME=LIMIT` (an estimate, accel_bias_x, or a quantity, accel_bias,
in the estimate's unit) where given, else the unit's pass limits: the station given with
--station, else the newest session's own station, else the data sheet. Aging is reported over a
span that supports it (labkit.registry.aging.MIN_AGING_*), else "not enough span".
"""
from __future__ import annotations

import csv
import json
import pathlib
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone

import numpy as np

import labkit
from labkit.core.errors import LabkitError
from labkit.core.jsonconv import to_jsonable
from labkit.registry.aging import (MIN_AGING_CALIBRATIONS, MIN_AGING_SPAN_DAYS,
                                   NOT_ENOUGH_SPAN, supported_aging_rate)
from labkit.registry.queries import Entry, calibrations
from labkit.registry.db import RegistryError, shown
from labkit.report import verdicts as V
from labkit.report.stats import RepeatabilityLimits


@dataclass
class HistoryOptions:
    limits: RepeatabilityLimits = field(default_factory=RepeatabilityLimits)
    absolute_limits: dict = field(default_factory=dict)     # name or quantity -> limit on |value|
    station: str | None = None          # a station file whose pass limits judge (--station)
    pass_limits: object = None          # PassLimits given directly (tests, programs)
    min_aging_span_days: float = MIN_AGING_SPAN_DAYS
    min_aging_calibrations: int = MIN_AGING_CALIBRATIONS


def _iso(t: datetime) -> str:
    return t.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def series_key(e: Entry) -> str:
    rate = f"{e.nominal_rate_hz:g} Hz" if e.nominal_rate_hz else "rate unknown"
    return f"{e.test_type} / {rate}"


def unit_limits(entries: list[Entry], serial: int, opts: HistoryOptions):
    """(PassLimits, where from) of the unit, as the module doc says."""
    from labkit.core.station import PassLimits, load_station
    from labkit.registry.facts import read_station_limits

    if opts.pass_limits is not None:
        return opts.pass_limits, "given"
    if opts.station:
        return load_station(opts.station).pass_limits(serial), f"station {opts.station}"
    for e in sorted(entries, key=lambda e: e.time_utc, reverse=True):
        found = read_station_limits(e.session_path, serial)
        if found is not None:      # a station naming no limits of its own: the data sheet's
            return found, ("data sheet" if found == PassLimits()
                           else f"the station of session {e.session_run_id}")
    return PassLimits(), "data sheet"


def _bound(name: str, quantity: str, unit_limits, opts: HistoryOptions) -> dict | None:
    """The absolute bound on |value| of one estimate, in its unit."""
    for key in (name, quantity):
        if key in opts.absolute_limits:
            lim = float(opts.absolute_limits[key])
            return {"kind": "absolute", "limit": lim, "low": -lim, "high": lim,
                    "source": f"--limit {key}"}
    if quantity in V.TO_LIMIT_UNIT:
        limits, source = unit_limits
        _, k = V.TO_LIMIT_UNIT[quantity]
        lim = float(limits.bound(quantity)) / k
        return {"kind": "absolute", "limit": lim, "low": -lim, "high": lim, "source": source}
    return None


def _judged(name: str, quantity: str, rows: list, unit_limits, opts: HistoryOptions) -> dict:
    """Points with their verdicts, the series' repeatability and the estimate's verdict."""
    band = _bound(name, quantity, unit_limits, opts)
    points = []
    for e, x in rows:
        v, sd = x["value"], x["sigma"]
        verdict = (None if band is None or v is None
                   else V.conformity(v, sd if sd is not None else 0.0, band["limit"]))
        points.append({"id": e.id, "time_utc": _iso(e.time_utc), "value": v, "sigma": sd,
                       "verdict": verdict, "pass": {"pass": True, "fail": False}.get(verdict)})
    marks = [p["verdict"] for p in points if p["verdict"] is not None]
    spread = None
    vals = [p["value"] for p in points]
    if quantity in V.TO_LIMIT_UNIT and len(points) > 1 and None not in vals:
        limits, source = unit_limits
        _, k = V.TO_LIMIT_UNIT[quantity]
        x = np.asarray(vals, float)
        u = np.asarray([p["sigma"] if p["sigma"] is not None else 0.0 for p in points], float)
        a = V.axis_verdict(x, u, limits.repeatability(quantity) / k, band["limit"],
                           opts.limits.pct(quantity), opts.limits.outlier_k, u)
        spread = {"mean": a["mean"], "max_deviation": a["max_deviation"],
                  "limit": limits.repeatability(quantity) / k, "verdict": a["absolute"],
                  "source": source, "max_deviation_pct": a["max_deviation_pct"],
                  "pct_limit": opts.limits.pct(quantity), "pct_reading": a["pct_reading"],
                  "pct": "information"}
        marks.append(a["absolute"])
    return {"band": band, "points": points, "repeatability": spread,
            "verdict": V.worst(marks) if marks else "no limit"}


def history_doc(entries: list[Entry], serial: int, opts: HistoryOptions) -> dict:
    """The history document (history.json) of one unit's current results."""
    if not entries:
        raise RegistryError(f"the registry holds no current calibration of unit {serial}")
    t0 = min(e.time_utc for e in entries)
    limits = unit_limits(entries, serial, opts)
    series = {}
    for e in entries:
        series.setdefault(series_key(e), []).append(e)
    out = []
    for key, ents in series.items():
        names = list(dict.fromkeys(n for e in ents for n in e.estimates))
        quantities = {}
        for name in names:
            rows = [(e, e.estimates[name]) for e in ents if name in e.estimates]
            q, unit = rows[0][1]["quantity"], rows[0][1]["unit"]
            judged = _judged(name, q, rows, limits, opts)
            points = judged["points"]
            days = [(e.time_utc - t0).total_seconds() / 86400 for e, _ in rows]
            fit = supported_aging_rate(
                days, [p["value"] for p in points],
                [p["sigma"] if p["sigma"] is not None else float("nan") for p in points],
                opts.min_aging_span_days, opts.min_aging_calibrations)
            quantities[name] = {"quantity": q, "axis": rows[0][1]["axis"], "unit": unit,
                                "aging": asdict(fit), **judged}
        out.append({"key": key, "n": len(ents), "estimates": quantities})
    first = entries[0]
    return to_jsonable({
        "unit_serial": serial, "unit_model": first.unit_model,
        "labkit_version": labkit.__version__,
        "generated_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "first_utc": _iso(t0), "last_utc": _iso(max(e.time_utc for e in entries)),
        "limits": {"repeatability_pct": {"accel_bias": opts.limits.accel_bias_pct,
                                         "gyro_drift": opts.limits.gyro_drift_pct},
                   "absolute": opts.absolute_limits, "pass_limits": limits[0].model_dump(),
                   "source": limits[1], "coverage": V.COVERAGE,
                   "aging_min_span_days": opts.min_aging_span_days,
                   "aging_min_calibrations": opts.min_aging_calibrations},
        "series": out,
        "calibrations": [_session_row(e) for e in entries]})


def _session_row(e: Entry) -> dict:
    return {"id": e.id, "time_utc": _iso(e.time_utc), "series": series_key(e),
            "session_path": e.session_path, "session_sha256": e.session_sha256,
            "session_status": e.session_status, "mounting_id": e.mounting_id,
            "operator": e.operator, "procedure_name": e.procedure_name,
            "procedure_sha256": e.procedure_sha256, "software_version": e.software_version,
            "recorded_utc": _iso(e.recorded_utc), "simulated": e.simulated,
            "supersedes": [s["id"] for s in e.supersedes],
            "estimates": {k: {"value": v["value"], "sigma": v["sigma"], "unit": v["unit"]}
                          for k, v in e.estimates.items()}}


def _write_csv(doc: dict, path: pathlib.Path) -> None:
    names = list(dict.fromkeys(n for c in doc["calibrations"] for n in c["estimates"]))
    head = ["id", "time_utc", "series", "mounting_id", "operator", "procedure_name",
            "session_status", "software_version", "session_path", "session_sha256"]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(head + [f"{n}{s}" for n in names for s in ("", "_sigma")])
        for c in doc["calibrations"]:
            est = c["estimates"]
            w.writerow([c[k] for k in head]
                       + [(est.get(n) or {}).get(k) for n in names for k in ("value", "sigma")])


def build_history(url: str, serial: int, out_dir, opts: HistoryOptions | None = None) -> dict:
    """Write index.html, history.json, history.csv and plots/ into out_dir; returns the doc
    (with "index" set to the page's path)."""
    from labkit.registry.history_plots import trend_figures
    from labkit.registry.html import render_history

    opts = opts or HistoryOptions()
    doc = history_doc(calibrations(url, serial), serial, opts)
    doc["registry"] = shown(url)
    out = pathlib.Path(out_dir)
    try:
        (out / "plots").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LabkitError(f"{out}: cannot create the history folder: {e.strerror}") from e
    doc["plots"] = trend_figures(doc, out / "plots")
    (out / "history.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    _write_csv(doc, out / "history.csv")
    index = out / "index.html"
    index.write_text(render_history(doc, plot_prefix="plots/"), encoding="utf-8")
    doc["index"] = str(index)
    return doc


def format_history(doc: dict) -> str:
    """Plain text: per series and estimate, the aging rate and the verdict."""
    n_sim = sum(1 for c in doc["calibrations"] if c["simulated"])
    lim = doc["limits"]
    lines = [f"IMU SN {doc['unit_serial']} ({doc['unit_model'] or 'model unknown'}): "
             f"{len(doc['calibrations'])} current calibration(s), {doc['first_utc']} .. "
             f"{doc['last_utc']}"
             + (f"; SIMULATED DATA: {n_sim} of them from simulated sessions" if n_sim else ""),
             f"verdicts: absolute limits ({lim['source']}: accel bias "
             f"{lim['pass_limits']['accel_bias_mg']:g} mg, gyro drift "
             f"{lim['pass_limits']['gyro_drift_deg_h']:g} deg/h), the report's rule; % of the "
             "mean is information. Aging from "
             f"{lim['aging_min_calibrations']} calibrations over {lim['aging_min_span_days']:g} days"]
    for s in doc["series"]:
        lines.append(f"{s['key']}: {s['n']} calibration(s)")
        lines.append(f"  {'estimate':<16}{'last value':>14}{'aging / year':>28}{'verdict':>14}")
        for name, q in s["estimates"].items():
            a, last = q["aging"], q["points"][-1]
            rate = (NOT_ENOUGH_SPAN if a["note"].startswith(NOT_ENOUGH_SPAN) else "—")
            if a["slope_per_year"] is not None:
                rate = f"{a['slope_per_year']:+.3g}" + (
                    "" if a["slope_se_per_year"] is None else f" +- {a['slope_se_per_year']:.2g}")
                rate += f" {q['unit']}"
            val = "—" if last["value"] is None else f"{last['value']:+.5g}"
            lines.append(f"  {name:<16}{val:>14}{rate:>28}{q['verdict']:>14}")
    return "\n".join(lines)
