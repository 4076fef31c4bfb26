"""`labkit history SERIAL`: every current calibration of one unit over time, per estimate its
trend, pass limits and aging rate, and the sessions behind it; HTML + CSV/JSON + PNG/SVG.

Series: results of one test type at one nominal rate (as the repeatability report groups
them), since a 20 Hz polled and a 133 Hz stream calibration differ by more than aging.
Pass limits: an absolute limit on |value| when one is given for the estimate (accel_bias_x) or
its quantity (accel_bias), else the repeatability limit of the quantity (RepeatabilityLimits:
within pct % of the series mean), else none.
"""
from __future__ import annotations

import csv
import json
import pathlib
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone

import labkit
from labkit.core.errors import LabkitError
from labkit.core.jsonconv import to_jsonable
from labkit.registry.aging import aging_rate
from labkit.registry.queries import Entry, calibrations
from labkit.registry.db import RegistryError, shown
from labkit.report.stats import RepeatabilityLimits


@dataclass
class HistoryOptions:
    limits: RepeatabilityLimits = field(default_factory=RepeatabilityLimits)
    absolute_limits: dict = field(default_factory=dict)     # name or quantity -> limit on |value|


def _iso(t: datetime) -> str:
    return t.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def series_key(e: Entry) -> str:
    rate = f"{e.nominal_rate_hz:g} Hz" if e.nominal_rate_hz else "rate unknown"
    return f"{e.test_type} / {rate}"


def _band(name: str, quantity: str, values: list, opts: HistoryOptions) -> dict | None:
    for key in (name, quantity):
        if key in opts.absolute_limits:
            lim = float(opts.absolute_limits[key])
            return {"kind": "absolute", "limit": lim, "low": -lim, "high": lim}
    if quantity in ("accel_bias", "gyro_drift"):
        vals = [v for v in values if v is not None]
        if not vals:
            return None
        mean, pct = sum(vals) / len(vals), opts.limits.pct(quantity)
        half = abs(mean) * pct / 100
        return {"kind": "repeatability", "pct": pct, "mean": mean, "low": mean - half,
                "high": mean + half}
    return None


def history_doc(entries: list[Entry], serial: int, opts: HistoryOptions) -> dict:
    """The history document (history.json) of one unit's current results."""
    if not entries:
        raise RegistryError(f"the registry holds no current calibration of unit {serial}")
    t0 = min(e.time_utc for e in entries)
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
            band = _band(name, q, [x["value"] for _, x in rows], opts)
            points = []
            for e, x in rows:
                v = x["value"]
                ok = None if band is None or v is None else band["low"] <= v <= band["high"]
                points.append({"id": e.id, "time_utc": _iso(e.time_utc), "value": v,
                               "sigma": x["sigma"], "pass": ok})
            days = [(e.time_utc - t0).total_seconds() / 86400 for e, _ in rows]
            fit = aging_rate(days, [p["value"] for p in points],
                             [p["sigma"] if p["sigma"] is not None else float("nan") for p in points])
            quantities[name] = {"quantity": q, "axis": rows[0][1]["axis"], "unit": unit,
                                "band": band, "points": points, "aging": asdict(fit),
                                "verdict": _verdict(points)}
        out.append({"key": key, "n": len(ents), "estimates": quantities})
    first = entries[0]
    return to_jsonable({
        "unit_serial": serial, "unit_model": first.unit_model,
        "labkit_version": labkit.__version__,
        "generated_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "first_utc": _iso(t0), "last_utc": _iso(max(e.time_utc for e in entries)),
        "limits": {"repeatability_pct": {"accel_bias": opts.limits.accel_bias_pct,
                                         "gyro_drift": opts.limits.gyro_drift_pct},
                   "absolute": opts.absolute_limits},
        "series": out,
        "calibrations": [_session_row(e) for e in entries]})


def _verdict(points) -> str:
    marks = [p["pass"] for p in points if p["pass"] is not None]
    return "no limit" if not marks else "pass" if all(marks) else "fail"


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
    lines = [f"IMU SN {doc['unit_serial']} ({doc['unit_model'] or 'model unknown'}): "
             f"{len(doc['calibrations'])} current calibration(s), {doc['first_utc']} .. "
             f"{doc['last_utc']}"]
    for s in doc["series"]:
        lines.append(f"{s['key']}: {s['n']} calibration(s)")
        lines.append(f"  {'estimate':<16}{'last value':>14}{'aging / year':>28}{'limits':>10}")
        for name, q in s["estimates"].items():
            a, last = q["aging"], q["points"][-1]
            rate = ("—" if a["slope_per_year"] is None else
                    f"{a['slope_per_year']:+.3g}" + ("" if a["slope_se_per_year"] is None
                                                     else f" +- {a['slope_se_per_year']:.2g}"))
            val = "—" if last["value"] is None else f"{last['value']:+.5g}"
            lines.append(f"  {name:<16}{val:>14}{rate + ' ' + q['unit']:>28}{q['verdict']:>10}")
    return "\n".join(lines)
