"""Field navigation report: trajectory CSV, GeoJSON, summary.json, index.html with figures.

Positions in the figures are metres north and east of the drive's start (the site of the
FieldData), through the start point's radii of curvature.
"""
from __future__ import annotations

import csv
import json
import math
import pathlib

import jinja2
import numpy as np

from labkit.core.jsonconv import to_jsonable
from labkit.core import earth
from labkit.nav.loose_stats import segment_stats
from labkit.report.html import TEMPLATES, num, pct
from labkit.report.plots import _fig, save

AXES_NED = ("north", "east", "down")


def _local(lat_deg, lon_deg, site):
    rm, rn = earth.radii_m(site.lat_rad)
    h = site.height_m
    return (np.radians(np.asarray(lat_deg) - site.latitude_deg) * (rm + h),
            np.radians(np.asarray(lon_deg) - site.longitude_deg) * (rn + h) * math.cos(site.lat_rad))


def table_49(primary, other=None):
    """Residual mean/std per segment and per case: rows of the thesis's table 4.9 in kind."""
    cases = {primary.summary["case"]: primary}
    if other is not None:
        cases.setdefault(other.summary["case"], other)
    rows = []
    for s in primary.segments:
        row = {"name": s["name"], "kind": s["kind"], "t0_s": s["t0_s"], "t1_s": s["t1_s"]}
        for c, res in sorted(cases.items()):
            row[f"case{c}"] = segment_stats(res.epochs, s["t0_s"], s["t1_s"])
        rows.append(row)
    return rows, sorted(cases)


def write_csv(result, path, start_utc: str | None = None):
    """trajectory.csv: a '#' line that says the time base, then one row per history instant:
    session time, UTC, position, velocity, attitude, their sigmas, the N-E covariance, the
    biases and whether a GPS position was used since the row before."""
    from labkit.core.gpstime import gps_seconds_at, utc_parts

    tr = result.trajectory
    t = tr["t_s"]
    cols = [("t_s", t)]
    if start_utc:
        start = _posix(start_utc)
        day, sod = utc_parts(gps_seconds_at(start) + t)
        cols.append(("utc", [_iso(d, x) for d, x in zip(day, sod)]))
    cols += [("lat_deg", tr["lat_deg"]), ("lon_deg", tr["lon_deg"]), ("h_m", tr["h_m"])]
    cols += [(f"v_{a}_mps", tr["vel_ned_mps"][:, i]) for i, a in enumerate("ned")]
    cols += [(f"{a}_deg", tr[f"{a}_deg"]) for a in ("roll", "pitch", "yaw")]
    cols += [(f"sigma_{a}_m", tr["sigma_ned_m"][:, i]) for i, a in enumerate(AXES_NED)]
    cols += [("cov_ne_m2", tr["cov_ne_m2"])]
    cols += [(f"sigma_v_{a}_mps", tr["sigma_vel_mps"][:, i]) for i, a in enumerate("ned")]
    cols += [(f"sigma_{a}_deg", tr["sigma_att_deg"][:, i])
             for i, a in enumerate(("roll", "pitch", "yaw"))]
    cols += [(f"accel_bias_{a}_mps2", tr["accel_bias_mps2"][:, i]) for i, a in enumerate("xyz")]
    cols += [(f"gyro_drift_{a}_dps", tr["gyro_drift_dps"][:, i]) for i, a in enumerate("xyz")]
    cols += [("gps_used", tr["gps_used"].astype(int))]
    fine = {"lat_deg", "lon_deg"}
    base = (f"# t_s: seconds on the session clock, 0 = the session's start ({start_utc}); utc: "
            "the same instant in UTC (leap seconds counted); navigated from the end of the "
            "static period" if start_utc else
            "# t_s: seconds on the session clock (simulated drive: world time); navigated from "
            "the end of the static period")
    with open(path, "w", newline="", encoding="utf-8") as f:
        f.write(base + "; gps_used: a GPS position fix was used since the row before\n")
        w = csv.writer(f)
        w.writerow([c[0] for c in cols])
        for k in range(t.size):
            w.writerow([v[k] if name == "utc" else (f"{v[k]:.9f}" if name in fine else
                        (str(int(v[k])) if name == "gps_used" else f"{v[k]:.6g}"))
                        for name, v in cols])


def _posix(iso: str) -> float:
    from labkit.core.gpstime import parse_utc

    return parse_utc(iso).timestamp()


def _iso(day_start: float, sod: float) -> str:
    """UTC ISO 8601 to the millisecond from a day and seconds of day (23:59:60.xxx kept)."""
    from datetime import datetime, timezone

    d = datetime.fromtimestamp(day_start, timezone.utc).strftime("%Y-%m-%d")
    ms = int(round(sod * 1000))
    hh, rem = divmod(ms, 3_600_000)
    mm, rem = divmod(rem, 60_000)
    if hh >= 24:                       # 23:59:60.xxx of a day with an inserted second
        hh, mm, rem = 23, 59, rem + 60_000 * (60 * (hh - 23) + mm - 59)
    return f"{d}T{hh:02d}:{mm:02d}:{rem // 1000:02d}.{rem % 1000:03d}Z"


def geojson(result, data_gps):
    tr = result.trajectory
    step = max(1, tr["t_s"].size // 5000)
    track = [[float(lo), float(la), float(h)] for lo, la, h in
             zip(tr["lon_deg"][::step], tr["lat_deg"][::step], tr["h_m"][::step])]
    feats = [{"type": "Feature", "properties": {"kind": "fused track"},
              "geometry": {"type": "LineString", "coordinates": track}}]
    g = data_gps
    for i in np.flatnonzero(g.has_fix):
        feats.append({"type": "Feature", "properties": {
            "kind": "gps fix", "t_s": float(g.t_s[i]), "pdop": float(g.pdop[i]),
            "used": bool(result.epochs["used_pos"][i])},
            "geometry": {"type": "Point", "coordinates": [float(g.lon_deg[i]),
                                                          float(g.lat_deg[i])]}})
    for o in result.outages:
        b = o["t_return_s"] if o["t_return_s"] is not None else float(tr["t_s"][-1])
        sel = (tr["t_s"] >= o["t_last_s"]) & (tr["t_s"] <= b)
        feats.append({"type": "Feature", "properties": {
            "kind": "outage", "gap": o["kind"], "t_last_s": o["t_last_s"],
            "t_return_s": o["t_return_s"], "duration_s": o["duration_s"]},
            "geometry": {"type": "LineString", "coordinates": [
                [float(lo), float(la)] for lo, la in zip(tr["lon_deg"][sel], tr["lat_deg"][sel])]}})
    return {"type": "FeatureCollection", "features": feats}


def fig_track(result, gps, site):
    fig, axs = _fig(7.5, 6.0, margins=(0.8, 1.1, 0.6, 0.4))
    ax = axs[0, 0]
    tr = result.trajectory
    n, e = _local(tr["lat_deg"], tr["lon_deg"], site)
    fx = gps.has_fix
    gn, ge = _local(gps.lat_deg[fx], gps.lon_deg[fx], site)
    sc = ax.scatter(ge, gn, c=np.clip(gps.pdop[fx], 1, 10), cmap="viridis_r", s=6, vmin=1,
                    vmax=10, label="GPS fixes (colour: PDOP)", zorder=2)
    ax.plot(e, n, color="#d62728", lw=1.0, label="fused track", zorder=3)
    for k, o in enumerate(result.outages):
        b = o["t_return_s"] if o["t_return_s"] is not None else tr["t_s"][-1]
        sel = (tr["t_s"] >= o["t_last_s"]) & (tr["t_s"] <= b)
        ax.plot(e[sel], n[sel], color="k", lw=3, alpha=0.35, zorder=1,
                label="no position update" if k == 0 else None)
    fig.colorbar(sc, ax=ax, label="PDOP", fraction=0.04)
    ax.set_xlabel("east of start (m)")
    ax.set_ylabel("north of start (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("track")
    return fig


def _shade(ax, result):
    for o in result.outages:
        b = o["t_return_s"] if o["t_return_s"] is not None else result.trajectory["t_s"][-1]
        ax.axvspan(o["t_last_s"], b, color="0.85", zorder=0)


def fig_residuals(result):
    fig, axs = _fig(8.0, 6.5, rows=3, sharex=True, margins=(0.8, 0.2, 0.55, 0.4))
    ep = result.epochs
    t = ep["t_s"]
    for i, name in enumerate(AXES_NED):
        ax = axs[i, 0]
        _shade(ax, result)
        y, s = ep["innovation"][:, i], ep["innovation_sigma"][:, i]
        used = ep["used_pos"]
        ax.fill_between(t, -s, s, color="#1f77b4", alpha=0.25, lw=0, label="±1σ (innovation)")
        ax.plot(t[used], y[used], ".", ms=2, color="#1f77b4", label="used")
        ax.plot(t[~used], y[~used], ".", ms=3, color="#d62728", label="gated")
        ax.set_ylabel(f"{name} (m)")
        lim = np.nanpercentile(np.abs(y[used]), 99.5) * 3 if used.any() else 5.0
        gated = np.abs(y[~used][np.isfinite(y[~used])])
        if gated.size:                 # show the rejected jumps, within reason
            lim = max(lim, min(1.1 * gated.max(), 60.0))
        ax.set_ylim(-max(lim, 1.0), max(lim, 1.0))
    axs[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
    axs[0, 0].set_title("GPS position minus filter prediction (grey: no position update)")
    axs[2, 0].set_xlabel("time (s)")
    return fig


def fig_pdop(result, pdop_max):
    fig, axs = _fig(8.0, 2.6)
    ax = axs[0, 0]
    _shade(ax, result)
    ep = result.epochs
    ax.plot(ep["t_s"], ep["pdop"], lw=0.8, color="#2ca02c")
    if math.isfinite(pdop_max):
        ax.axhline(pdop_max, color="#d62728", lw=0.8, ls="--", label=f"gate {pdop_max:g}")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("PDOP")
    return fig


def fig_sigma(result):
    fig, axs = _fig(8.0, 2.6)
    ax = axs[0, 0]
    _shade(ax, result)
    tr = result.trajectory
    ax.semilogy(tr["t_s"], np.hypot(tr["sigma_ned_m"][:, 0], tr["sigma_ned_m"][:, 1]),
                lw=0.8, label="horizontal")
    ax.semilogy(tr["t_s"], tr["sigma_ned_m"][:, 2], lw=0.8, label="down")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position 1σ (m)")
    ax.legend(loc="upper right", fontsize=8)
    return fig


def write_navigation_report(result, out_dir, data=None, other=None) -> pathlib.Path:
    """Write every file of the report into out_dir; returns index.html's path.

    data: the FieldData the result came from (for the GPS fixes and the site); other: the same
    drive under the other PDOP case, for table 4.9's second column."""
    out = pathlib.Path(out_dir)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    gps, site = data.gps, data.site
    write_csv(result, out / "trajectory.csv", result.meta.get("start_utc"))
    (out / "track.geojson").write_text(json.dumps(geojson(result, gps)), encoding="utf-8")
    rows, cases = table_49(result, other)
    doc = summary_document(result, other)
    (out / "summary.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    figs = {"track": fig_track(result, gps, site), "residuals": fig_residuals(result),
            "pdop": fig_pdop(result, result.summary["pdop_max"] or math.inf),
            "sigma": fig_sigma(result)}
    for name, fig in figs.items():
        save(fig, out / "plots", name)
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True)
    env.filters.update(num=num, pct=pct)
    html = env.get_template("navigation.html.j2").render(doc=doc, figures=list(figs),
                                                         axes=AXES_NED)
    (out / "index.html").write_text(html, encoding="utf-8")
    return out / "index.html"


def _load_calibration(path):
    """The --calibration document, checked before any navigating (or simulating) begins."""
    from labkit.calib.result import CalibResult
    from labkit.core.errors import LabkitError
    from labkit.core.jsondoc import read_json_document

    if isinstance(path, dict):
        return path
    doc = read_json_document(path, "--calibration")
    if isinstance(doc, list) and len(doc) == 1:
        doc = doc[0]
    if not isinstance(doc, dict):
        raise LabkitError(f"{path}: --calibration: expected one result object (labkit "
                          "calibrate --json of one session)")
    try:
        CalibResult.from_json_dict(doc)
    except (KeyError, TypeError, ValueError) as e:
        raise LabkitError(f"{path}: --calibration: not a labkit calibration result: missing "
                          f"or bad {e}") from None
    return doc


def summary_document(result, other=None) -> dict:
    """What summary.json holds (and `navigate --json` prints)."""
    rows, cases = table_49(result, other)
    doc = to_jsonable({"title": title_of(result.meta), "summary": result.summary,
                       "outages": result.outages, "segments": result.segments,
                       "table_4_9": rows, "cases": cases, "options": result.options,
                       "meta": result.meta})
    if result.truth_eval is not None:
        doc["truth_outages"] = to_jsonable(result.truth_eval["outages"])
    return doc


def title_of(meta: dict) -> str:
    """The session's file name, or the scenario and its seed; 'field drive' if neither."""
    if meta.get("session"):
        return pathlib.Path(str(meta["session"])).name
    if meta.get("scenario"):
        seed = meta.get("seed")
        return f"scenario {meta['scenario']}" + (f", seed {seed}" if seed is not None else "")
    return "field drive"


def navigate_scenario(scenario, seed=None, out_dir=None, options=None, calibration=None):
    """Simulate a drive in-process, navigate it (and the other PDOP case for table 4.9), and
    write the report if out_dir is given. Returns (summary document, index.html path | None)."""
    from labkit.nav.field import field_data_from_scenario

    calibration = _load_calibration(calibration) if calibration else None
    data = field_data_from_scenario(scenario, seed=seed)
    return navigate_data(data, f"scenario {scenario}", out_dir, options, calibration)


def navigate_session(path, out_dir=None, options=None, calibration=None):
    """Navigate a recorded field session (its imu and gps groups; the truth too when it is a
    simulated drive); the same outputs as navigate_scenario."""
    from labkit.nav.field_session import field_data_from_session

    calibration = _load_calibration(calibration) if calibration else None
    data = field_data_from_session(path)
    return navigate_data(data, str(path), out_dir, options, calibration)


def navigate_data(data, what, out_dir=None, options=None, calibration=None):
    from dataclasses import replace

    from labkit.core.errors import LabkitError
    from labkit.nav.loose import NavOptions, navigate

    opts = options or NavOptions()
    if calibration:
        opts = replace(opts, calibration=_load_calibration(calibration))
    try:
        result = navigate(data, opts)
        other_gate = 5.0 if not math.isfinite(opts.pdop_max) else math.inf
        other = navigate(data, replace(opts, pdop_max=other_gate))
    except LabkitError as e:
        raise LabkitError(f"{what}: {e}") from None
    index = None
    if out_dir is not None:
        index = write_navigation_report(result, out_dir, data=data, other=other)
        doc = json.loads((pathlib.Path(out_dir) / "summary.json").read_text(encoding="utf-8"))
    else:
        doc = json.loads(json.dumps(summary_document(result, other)))
    return doc, index


def format_summary(doc) -> str:
    """The console's account of a navigation: what was done, what the filter found, each gap's
    error budget beside what the fix at its return showed; against the truth when there is one.
    The filter's own sigmas are said to be its own (they are not errors measured)."""
    s = doc["summary"]
    st = s.get("static")
    nz = s["gps_noise_scale"]
    lines = [f"labkit navigate {doc.get('title', '')}: case {s['case']} (PDOP gate "
             f"{s['pdop_max']}), {s['duration_s']:.1f} s, {s['imu_samples']} IMU samples, "
             f"{s['gps_fixes']} fixes, {s['position_updates']} position updates "
             f"({s['gated_position']} gated, {s['rejected_position']} rejected by the "
             f"innovation gate)"]
    if st is not None:
        lines.append(f"static period {st['t0_s']:.1f}-{st['t1_s']:.1f} s ({st['duration_s']:.1f} s; "
                     f"ended by {st['source']})")
    for note in s["initial"]["notes"]:
        lines.append(f"note: {note}")
    lines.append(f"initial attitude ({s['initial']['attitude_source']}): "
                 + ", ".join(f"{v:.3f}" for v in s["initial"]["attitude_deg"]) + " deg")
    if s["dops_modelled"] or s["dops_missing"]:
        lines.append(f"DOPs from the model: {s['dops_modelled']} fixes without VDOP/PDOP, "
                     f"{s['dops_missing']} without any DOP")
    lines.append("GPS white noise " + (
        f"scaled from the innovations: position x{nz['position_median']:.2f}, velocity "
        f"x{nz['velocity_median']:.2f} (median; at most x{nz['position_max']:.2f}, "
        f"x{nz['velocity_max']:.2f})" if nz["estimated"] else "as configured (not estimated)"))
    nh = s.get("nonholonomic") or {}
    if nh.get("applied"):
        lines.append(f"lateral-velocity constraint: {nh['applied']} applied, {nh['rejected']} "
                     f"rejected; mount yaw {nh['mount_yaw_deg']:+.2f} +- "
                     f"{nh['mount_yaw_sigma_deg']:.2f} deg")
    nis = "-" if s["nis_mean"] is None else f"{s['nis_mean']:.2f}"
    lines.append(f"filter's own median horizontal 1-sigma {s['sigma_h_median_m']:.2f} m (its "
                 f"uncertainty, not a measured error); mean NIS {nis}")
    t = s.get("truth")
    if t:
        lines.append(f"against truth: horizontal RMS {t['rms_h_good_m']:.2f} m where GPS is good "
                     f"(raw {t['raw_rms_h_good_m']:.2f} m), inside 3-sigma "
                     f"{100 * t['inside_3sigma_h']:.1f} %, position NEES {t['nees_pos_mean']:.2f}; "
                     f"heading error max {t['max_error_yaw_deg']:.2f} deg, inside 3-sigma "
                     f"{100 * t['inside_3sigma_yaw']:.1f} %")
    lines.append("error budget of each gap: predicted = the filter's 95 % radius at the return, "
                 "free coast = a coast without constraints from the state at its start, "
                 "measured = the first fix after it minus the prediction")
    lines.append(f"{'gap':<4}{'kind':<9}{'from s':>9}{'to s':>9}{'dur s':>7}{'predicted m':>12}"
                 f"{'free coast m':>13}{'measured m':>11}{'sigma back s':>13}")
    f = (lambda v, w, p=1: f"{'-':>{w}}" if v is None else f"{v:>{w}.{p}f}")
    for k, o in enumerate(doc["outages"], 1):
        lines.append(f"{k:<4}{o['kind']:<9}{o['t_last_s']:>9.1f}{f(o['t_return_s'], 9)}"
                     f"{o['duration_s']:>7.1f}{f(o['filter_r95_end_m'], 12)}"
                     f"{f(o['budget_r95_m'], 13)}{f(o['measured_gap_m'], 11, 2)}"
                     f"{f(o['settle_s'], 13)}")
    return "\n".join(lines)
