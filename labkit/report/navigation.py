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


def write_csv(result, path):
    tr = result.trajectory
    cols = [("t_s", tr["t_s"]), ("lat_deg", tr["lat_deg"]), ("lon_deg", tr["lon_deg"]),
            ("h_m", tr["h_m"])]
    cols += [(f"v_{a}_mps", tr["vel_ned_mps"][:, i]) for i, a in enumerate("ned")]
    cols += [(f"{a}_deg", tr[f"{a}_deg"]) for a in ("roll", "pitch", "yaw")]
    cols += [(f"sigma_{a}_m", tr["sigma_ned_m"][:, i]) for i, a in enumerate(AXES_NED)]
    cols += [(f"sigma_v_{a}_mps", tr["sigma_vel_mps"][:, i]) for i, a in enumerate("ned")]
    cols += [(f"sigma_{a}_deg", tr["sigma_att_deg"][:, i])
             for i, a in enumerate(("roll", "pitch", "yaw"))]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow([c[0] for c in cols])
        data = np.column_stack([c[1] for c in cols])
        for row in data:
            w.writerow([f"{v:.9f}" if k in (1, 2) else f"{v:.6g}" for k, v in enumerate(row)])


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
    write_csv(result, out / "trajectory.csv")
    (out / "track.geojson").write_text(json.dumps(geojson(result, gps)), encoding="utf-8")
    rows, cases = table_49(result, other)
    doc = to_jsonable({"summary": result.summary, "outages": result.outages,
                       "segments": result.segments, "table_4_9": rows, "cases": cases,
                       "options": result.options, "meta": result.meta})
    if result.truth_eval is not None:
        doc["truth_outages"] = to_jsonable(result.truth_eval["outages"])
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
    from labkit.core.errors import LabkitError

    try:
        doc = json.loads(pathlib.Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise LabkitError(f"{path}: cannot read the calibration JSON: {e}") from None
    if isinstance(doc, list):           # several sessions printed: take the first
        doc = doc[0] if doc else {}
    if not isinstance(doc, dict):
        raise LabkitError(f"{path}: expected a calibration JSON object")
    return doc


def navigate_scenario(scenario, seed=None, out_dir=None, pdop_max=5.0, gate_velocity=False,
                      initial_attitude_deg=None, calibration=None):
    """Simulate a drive in-process, navigate it (and the other PDOP case for table 4.9), and
    write the report if out_dir is given. Returns (summary document, index.html path | None)."""
    from labkit.nav.field import field_data_from_scenario

    data = field_data_from_scenario(scenario, seed=seed)
    return navigate_data(data, f"scenario {scenario}", out_dir, pdop_max, gate_velocity,
                         initial_attitude_deg, calibration)


def navigate_session(path, out_dir=None, pdop_max=5.0, gate_velocity=False,
                     initial_attitude_deg=None, calibration=None):
    """Navigate a recorded field session (its imu and gps groups; the truth too when it is a
    simulated drive); the same outputs as navigate_scenario."""
    from labkit.nav.field_session import field_data_from_session

    data = field_data_from_session(path)
    return navigate_data(data, str(path), out_dir, pdop_max, gate_velocity,
                         initial_attitude_deg, calibration)


def navigate_data(data, what, out_dir=None, pdop_max=5.0, gate_velocity=False,
                  initial_attitude_deg=None, calibration=None):
    from dataclasses import replace

    from labkit.core.errors import LabkitError
    from labkit.nav.loose import NavOptions, navigate

    cal = _load_calibration(calibration) if calibration else None
    opts = NavOptions(pdop_max=pdop_max, gate_velocity=gate_velocity, calibration=cal,
                      initial_attitude_deg=initial_attitude_deg)
    try:
        result = navigate(data, opts)
        other_gate = 5.0 if not math.isfinite(pdop_max) else math.inf
        other = navigate(data, replace(opts, pdop_max=other_gate))
    except LabkitError as e:
        raise LabkitError(f"{what}: {e}") from None
    index = None
    if out_dir is not None:
        index = write_navigation_report(result, out_dir, data=data, other=other)
        doc = json.loads((pathlib.Path(out_dir) / "summary.json").read_text(encoding="utf-8"))
    else:
        rows, cases = table_49(result, other)
        doc = to_jsonable({"summary": result.summary, "outages": result.outages,
                           "segments": result.segments, "table_4_9": rows, "cases": cases,
                           "options": result.options, "meta": result.meta})
    return doc, index


def format_summary(doc) -> str:
    s = doc["summary"]
    lines = [f"labkit navigate: case {s['case']} (PDOP gate {s['pdop_max']}), "
             f"{s['duration_s']:.1f} s, {s['imu_samples']} IMU samples, {s['gps_fixes']} fixes, "
             f"{s['position_updates']} position updates ({s['gated_position']} gated)",
             f"initial attitude ({s['initial']['attitude_source']}): "
             + ", ".join(f"{v:.3f}" for v in s["initial"]["attitude_deg"]) + " deg",
             f"median horizontal 1-sigma {s['sigma_h_median_m']:.2f} m, mean NIS "
             f"{s['nis_mean']:.2f}"]
    t = s.get("truth")
    if t:
        lines.append(f"against truth: horizontal RMS {t['rms_h_good_m']:.2f} m where GPS is good "
                     f"(raw {t['raw_rms_h_good_m']:.2f} m), inside 3-sigma "
                     f"{100 * t['inside_3sigma_h']:.1f} %, position NEES {t['nees_pos_mean']:.2f}")
    lines.append(f"{'gap':<4}{'kind':<8}{'from s':>9}{'to s':>9}{'dur s':>7}{'settle s':>9}")
    for k, o in enumerate(doc["outages"], 1):
        ret = "-" if o["t_return_s"] is None else f"{o['t_return_s']:.1f}"
        st = "-" if o["settle_s"] is None else f"{o['settle_s']:.1f}"
        lines.append(f"{k:<4}{o['kind']:<8}{o['t_last_s']:>9.1f}{ret:>9}{o['duration_s']:>7.1f}"
                     f"{st:>9}")
    return "\n".join(lines)
