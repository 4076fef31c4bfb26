"""History figures: per quantity, one panel per axis, each calibration as a point with its
+-1 sigma and +-2 sigma bars, the fitted aging line with its +-1 standard-error band, and the
pass limits."""
from __future__ import annotations

import pathlib
from datetime import datetime

import matplotlib

matplotlib.use("Agg")
import matplotlib.dates as mdates  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from labkit.registry.aging import DAYS_PER_YEAR  # noqa: E402
from labkit.report.plots import save  # noqa: E402

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#ff7f0e")
PANEL_W_IN, H_IN = 3.6, 3.2


def _time(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def _panel(ax, series_list: list, name: str) -> None:
    for k, (key, q) in enumerate(series_list):
        c = COLORS[k % len(COLORS)]
        pts = [p for p in q["points"] if p["value"] is not None]
        if not pts:
            continue
        t = [_time(p["time_utc"]) for p in pts]
        y = np.array([p["value"] for p in pts], float)
        sd = np.array([p["sigma"] if p["sigma"] is not None else np.nan for p in pts], float)
        ax.errorbar(t, y, yerr=2 * sd, fmt="none", ecolor=c, alpha=0.35, elinewidth=3)
        ax.errorbar(t, y, yerr=sd, fmt="o", color=c, ms=4, capsize=2, label=key)
        fail = [i for i, p in enumerate(pts) if p["pass"] is False]
        if fail:
            ax.plot([t[i] for i in fail], y[fail], "x", color="k", ms=8, mew=1.5)
        a = q["aging"]
        if a["slope_per_year"] is not None and len(t) > 1:
            tt = [min(t) + (max(t) - min(t)) * f for f in np.linspace(0, 1, 25)]
            yrs = np.array([(x - min(t)).total_seconds() / 86400 / DAYS_PER_YEAR for x in tt])
            fit = a["value_at_start"] + a["slope_per_year"] * yrs
            ax.plot(tt, fit, "-", color=c, lw=1)
            if a["slope_se_per_year"] is not None and a["value_at_mean_se"] is not None:
                dt = yrs - a["t_mean_days"] / DAYS_PER_YEAR       # line s.e. about its pivot
                se = np.hypot(a["value_at_mean_se"], a["slope_se_per_year"] * dt)
                ax.fill_between(tt, fit - se, fit + se, color=c, alpha=0.12, lw=0)
        band = q["band"]
        if band is not None:
            for v in (band["low"], band["high"]):
                ax.axhline(v, color=c, ls="--", lw=0.8)
    ax.set_title(name, fontsize=9)
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(mdates.AutoDateLocator(maxticks=5))
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(ax.xaxis.get_major_locator()))


def trend_figure(doc: dict, quantity: str) -> Figure:
    names = list(dict.fromkeys(n for s in doc["series"] for n, q in s["estimates"].items()
                               if q["quantity"] == quantity))
    w_in = PANEL_W_IN * len(names) + 0.8
    fig = Figure(figsize=(w_in, H_IN), dpi=96)
    axs = fig.subplots(1, len(names), squeeze=False)[0]
    fig.subplots_adjust(left=0.9 / w_in, right=1 - 0.15 / w_in, bottom=0.28, top=0.8, wspace=0.35)
    unit = ""
    for ax, name in zip(axs, names):
        series_list = [(s["key"], s["estimates"][name]) for s in doc["series"]
                       if name in s["estimates"]]
        unit = series_list[0][1]["unit"]
        _panel(ax, series_list, name)
    axs[0].set_ylabel(unit)
    handles, labels = axs[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8,
                   frameon=False)
    fig.suptitle(f"IMU SN {doc['unit_serial']}: {quantity.replace('_', ' ')} "
                 "(bars 1 and 2 sigma, line: aging fit +-1 s.e., dashed: pass limits)", fontsize=9)
    return fig


def trend_figures(doc: dict, plot_dir: pathlib.Path) -> dict:
    """{quantity: {"png", "svg"}} written into plot_dir."""
    quantities = list(dict.fromkeys(q["quantity"] for s in doc["series"]
                                    for q in s["estimates"].values()))
    return {q: save(trend_figure(doc, q), plot_dir, f"trend_{q}") for q in quantities}
