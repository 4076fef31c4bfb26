"""Report figures (matplotlib, Agg, no pyplot state): each function returns a Figure and `save`
writes it as PNG and SVG."""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
matplotlib.rcParams["svg.fonttype"] = "none"      # text stays text: smaller, faster, searchable
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import LogLocator, NullFormatter  # noqa: E402

AXES = ("x", "y", "z")
COLORS = ("#1f77b4", "#d62728", "#2ca02c")
DPI = 96
MAX_POINTS = 2000
STATE_LABELS = {"height_m": "height", "v_n_mps": "$V_N$", "v_e_mps": "$V_E$", "v_d_mps": "$V_D$",
                "roll_deg": "roll", "pitch_deg": "pitch", "yaw_deg": "yaw"}


def _fig(w_in: float, h_in: float, rows: int = 1, cols: int = 1, *, margins=None, **kw):
    """Figure with fixed margins (inches): an automatic layout would cost more than the drawing
    itself, twice per figure."""
    left, right, bottom, top = margins or (0.75, 0.15, 0.5, 0.45)
    fig = Figure(figsize=(w_in, h_in), dpi=DPI)
    axs = fig.subplots(rows, cols, squeeze=False, **kw)
    fig.subplots_adjust(left=left / w_in, right=1 - right / w_in, bottom=bottom / h_in,
                        top=1 - top / h_in, wspace=0.3, hspace=0.35)
    return fig, axs


def _stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_POINTS)))


def render(job: tuple) -> dict:
    """One figure from a picklable job (function name, keyword arguments, folder, file stem)."""
    fn, kwargs, out_dir, name = job
    return save(FIGURES[fn](**kwargs), out_dir, name)


def render_all(jobs: list, workers: int = 1, on_done=None) -> list[dict]:
    """Render jobs in order; with workers > 1, in forked processes (the drawing is CPU-bound
    and matplotlib holds the GIL). on_done(k) is called as the k-th figure is done."""
    def told(results):
        out = []
        for r in results:
            out.append(r)
            if on_done is not None:
                on_done(len(out))
        return out

    if workers <= 1 or len(jobs) < 4:
        return told(render(j) for j in jobs)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        return told(pool.map(render, jobs, chunksize=max(1, len(jobs) // (4 * workers))))


def save(fig: Figure, out_dir, name: str) -> dict:
    """Write name.png and name.svg into out_dir; returns their file names."""
    out = pathlib.Path(out_dir)
    fig.savefig(out / f"{name}.png", dpi=DPI, metadata={"Software": None})
    fig.savefig(out / f"{name}.svg", metadata={"Date": None})
    return {"png": f"{name}.png", "svg": f"{name}.svg"}


def convergence_figure(history: dict, title: str, truth: dict | None = None,
                       convergence_time_s: float | None = None,
                       record_sigma: dict | None = None) -> Figure:
    """Bias and drift estimates against time with the filter's +-1 sigma envelope (thesis
    figures 4.2 to 4.7): accelerometer biases on top, gyro drifts below, one panel per axis.
    record_sigma ({"accel_bias_mps2", "gyro_drift_dps"}: (3,)) marks the final estimate's
    record sigma (noise + mounting) at the end, where the mounting makes it wider."""
    fig, axs = _fig(10.5, 5.2, 2, 3, sharex=True)
    t = np.asarray(history.get("t_s", []), float)
    t = t - t[0] if len(t) else t
    rows = (("accel_bias_mps2", "accel_bias_sigma_mps2", "accel bias", "m/s$^2$", "accel_bias_mps2"),
            ("gyro_drift_dps", "gyro_drift_sigma_dps", "gyro drift", "deg/s", "gyro_drift_dps"))
    for r, (k_est, k_sd, name, unit, k_truth) in enumerate(rows):
        est = np.asarray(history.get(k_est, np.empty((0, 3))), float)
        sd = np.asarray(history.get(k_sd, np.empty((0, 3))), float)
        for j in range(3):
            ax = axs[r, j]
            if len(t) and est.shape == (len(t), 3):
                ax.fill_between(t, est[:, j] - sd[:, j], est[:, j] + sd[:, j], color=COLORS[j],
                                alpha=0.22, linewidth=0, label="$\\pm 1\\sigma$")
                ax.plot(t, est[:, j], color=COLORS[j], linewidth=1.2, label="estimate")
                # the envelope starts at the prior; zoom on where the estimate settles
                tail = est[len(t) // 5:, j]
                tail_sd = sd[len(t) // 5:, j]
                lo, hi = np.min(tail - 3 * tail_sd), np.max(tail + 3 * tail_sd)
                if truth and truth.get(k_truth) is not None:
                    tv = float(truth[k_truth][j])
                    ax.axhline(tv, color="k", linestyle="--", linewidth=0.9, label="simulator truth")
                    lo, hi = min(lo, tv), max(hi, tv)
                if record_sigma and record_sigma.get(k_truth) is not None:
                    rs = float(record_sigma[k_truth][j])
                    ax.errorbar([t[-1]], [est[-1, j]], yerr=[rs], fmt="none", ecolor="k",
                                elinewidth=1.4, capsize=4, label="record $1\\sigma$")
                    lo, hi = min(lo, est[-1, j] - 1.2 * rs), max(hi, est[-1, j] + 1.2 * rs)
                pad = 0.15 * (hi - lo) if hi > lo else 1e-6
                ax.set_ylim(lo - pad, hi + pad)
            if convergence_time_s is not None:
                ax.axvline(convergence_time_s, color="0.4", linestyle=":", linewidth=0.9,
                           label="converged")
            ax.set_title(f"{name} {AXES[j]}", fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(unit, fontsize=9)
            if r == 1:
                ax.set_xlabel("time since start of record (s)", fontsize=8)
    axs[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return fig


def temperature_figure(t_s, temp_c, title: str, segments: list | None = None) -> Figure:
    fig, axs = _fig(10.5, 2.4)
    ax = axs[0, 0]
    t = np.asarray(t_s, float)
    y = np.asarray(temp_c, float)
    s = _stride(len(t))
    if len(t):
        ax.plot(t[::s], y[::s], color="#9467bd", linewidth=1.0)
    for seg in segments or []:
        ax.axvspan(seg["t_start_s"], seg["t_end_s"], color="0.85", alpha=0.5, linewidth=0)
        ax.text(seg["t_start_s"], 1.0, " " + seg["label"], transform=ax.get_xaxis_transform(),
                fontsize=7, va="top", color="0.35")
    ax.set_xlabel("run time (s)", fontsize=8)
    ax.set_ylabel("IMU temperature (°C)", fontsize=8)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    return fig


def allan_figure(curves: dict, title: str) -> Figure:
    """Overlapping Allan deviation per axis, log-log, with the confidence band; the tau = 1 s
    line (random walk) and the floor (bias instability) marked."""
    fig, axs = _fig(10.5, 3.8, 1, 2)
    for c, (sensor, unit) in enumerate((("gyro", "deg/s"), ("accel", "m/s$^2$"))):
        ax = axs[0, c]
        for j, cv in enumerate(curves.get(sensor, [])):
            if len(cv.tau_s) == 0:
                continue
            ax.fill_between(cv.tau_s, cv.lo, cv.hi, color=COLORS[j], alpha=0.18, linewidth=0)
            ax.loglog(cv.tau_s, cv.adev, "o-", color=COLORS[j], markersize=2.5, linewidth=1.0,
                      label=f"{cv.axis}")
            tau_b = cv.coefficients.get("bias_instability_tau_s")
            if tau_b is not None:
                ax.plot([tau_b], [cv.adev.min()], "v", color=COLORS[j], markersize=6)
        ax.axvline(1.0, color="0.5", linestyle=":", linewidth=0.9)
        ax.set_xlabel("averaging time $\\tau$ (s)", fontsize=8)
        ax.set_ylabel(f"Allan deviation $\\sigma(\\tau)$ ({unit})", fontsize=8)
        ax.set_title("gyro" if sensor == "gyro" else "accelerometer", fontsize=9)
        ax.grid(which="major", alpha=0.35)
        for a in (ax.xaxis, ax.yaxis):   # minor ticks at 2 and 5 only, unlabelled: cheap to draw
            a.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            a.set_minor_formatter(NullFormatter())
        ax.grid(which="minor", alpha=0.12)
        ax.tick_params(labelsize=8)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, title="axis  (▼ floor)", title_fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig


def repeatability_figure(rep: dict, title: str) -> Figure:
    """Deviation of each mounting from the group mean per axis, in mg and deg/h, with the
    estimate's record sigma (dark bar) and the predicted spread (light bar); the absolute pass
    limit is drawn when it falls inside the view, else named in the title."""
    fig, axs = _fig(10.5, 3.4, 1, 2)
    for c, q in enumerate(("accel_bias", "gyro_drift")):
        ax = axs[0, c]
        r = rep[q]
        mounts = r["mountings"]
        k = float(r["to_user"])
        width = 0.8 / max(1, len(mounts))
        x = np.arange(3)
        reach = 0.0
        for i, mnt in enumerate(mounts):
            dev = k * np.asarray([np.nan if v is None else v for v in mnt["deviation"]], float)
            sig = k * np.asarray(mnt["sigma"], float)
            spread = (k * np.asarray(mnt["spread"], float) if mnt.get("spread") is not None
                      else None)
            pos = x - 0.4 + width * (i + 0.5)
            ax.bar(pos, np.nan_to_num(dev), width * 0.9, color=COLORS[i % 3], alpha=0.75,
                   label=mnt["mounting_id"] + (" (outlier)" if mnt["outlier"] else ""),
                   edgecolor="k" if mnt["outlier"] else "none", linewidth=1.2)
            if spread is not None:
                ax.errorbar(pos, np.nan_to_num(dev), yerr=spread, fmt="none", ecolor="0.65",
                            elinewidth=4, alpha=0.6)
            ax.errorbar(pos, np.nan_to_num(dev), yerr=sig, fmt="none", ecolor="k",
                        elinewidth=0.9, capsize=2)
            reach = max(reach, float(np.nanmax(np.abs(dev) + np.maximum(
                sig, spread if spread is not None else 0))))
        limit = float(r["limit_user"])
        top = 1.25 * max(reach, 1e-12)
        if limit <= top:
            ax.axhspan(-limit, limit, color="#2ca02c", alpha=0.08, linewidth=0)
            for b in (-limit, limit):
                ax.axhline(b, color="#2ca02c", linestyle="--", linewidth=0.9)
            top = max(top, 1.1 * limit)
            where = ""
        else:
            where = " (off scale)"
        ax.set_ylim(-top, top)
        ax.axhline(0, color="k", linewidth=0.6)
        ax.set_xticks(x, [f"{q.split('_')[0]} {a}" for a in AXES], fontsize=8)
        ax.set_ylabel(f"deviation from the mean ({r['user_unit']})", fontsize=8)
        name = "accelerometer biases" if c == 0 else "gyro drifts"
        ax.set_title(f"{name}: limit ±{limit:g} {r['user_unit']}{where}", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, title="mounting (bar: record 1σ, grey: predicted spread)",
                  title_fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig


def warm_start_figure(zero: dict, warm: dict, title: str, zero_time_s: float | None = None,
                      warm_time_s: float | None = None) -> Figure:
    """The same record calibrated from zero and warm-started (thesis figures 4.2/4.3, 4.4/4.5,
    4.6/4.7): each estimate with its filter 1-sigma envelope, one panel per bias."""
    fig, axs = _fig(10.5, 5.2, 2, 3, sharex=True)
    rows = (("accel_bias_mps2", "accel_bias_sigma_mps2", "accel bias", "m/s$^2$"),
            ("gyro_drift_dps", "gyro_drift_sigma_dps", "gyro drift", "deg/s"))
    runs = (("from zero", zero, zero_time_s, "-", "#7f7f7f"),
            ("warm start", warm, warm_time_s, "-", "#d62728"))
    for r, (k_est, k_sd, name, unit) in enumerate(rows):
        for j in range(3):
            ax = axs[r, j]
            lo, hi = np.inf, -np.inf
            for label, h, t_c, style, color in runs:
                t = np.asarray(h.get("t_s", []), float)
                est = np.asarray(h.get(k_est, np.empty((0, 3))), float)
                sd = np.asarray(h.get(k_sd, np.empty((0, 3))), float)
                if not len(t) or est.shape != (len(t), 3):
                    continue
                t = t - t[0]
                ax.fill_between(t, est[:, j] - sd[:, j], est[:, j] + sd[:, j], color=color,
                                alpha=0.18, linewidth=0)
                ax.plot(t, est[:, j], style, color=color, linewidth=1.1, label=label)
                if t_c is not None:
                    ax.axvline(t_c, color=color, linestyle=":", linewidth=0.9)
                tail = slice(len(t) // 5, None)
                lo = min(lo, float(np.min(est[tail, j] - 3 * sd[tail, j])))
                hi = max(hi, float(np.max(est[tail, j] + 3 * sd[tail, j])))
            if np.isfinite(lo) and hi > lo:
                pad = 0.15 * (hi - lo)
                ax.set_ylim(lo - pad, hi + pad)
            ax.set_title(f"{name} {AXES[j]}", fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(unit, fontsize=9)
            if r == 1:
                ax.set_xlabel("time since start of record (s)", fontsize=8)
    axs[0, 0].legend(fontsize=7, loc="best", title="dotted: converged", title_fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig


def rate_figure(cmp: dict, title: str) -> Figure:
    """Thesis table 4.2 in kind: final 1-sigma of each navigation state per rate (log scale),
    and the convergence time per rate."""
    from labkit.report.stats import TABLE_42_KEYS

    fig, axs = _fig(10.5, 3.2, 1, 2, width_ratios=(3, 1))
    rows = cmp["rows"]
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(TABLE_42_KEYS))
    ax = axs[0, 0]
    for i, row in enumerate(rows):
        v = [row["final_sigma"].get(k) or np.nan for k in TABLE_42_KEYS]
        ax.bar(x - 0.4 + width * (i + 0.5), v, width * 0.9, label=f"{row['rate_hz']:g} Hz")
    ax.set_yscale("log")
    ax.set_xticks(x, [STATE_LABELS[k] for k in TABLE_42_KEYS], fontsize=8)
    ax.set_ylabel("final 1$\\sigma$ (m, m/s, deg)", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(axis="y", which="both", alpha=0.3)
    ax.tick_params(labelsize=8)
    ax2 = axs[0, 1]
    conv = [row["convergence_time_s"] or np.nan for row in rows]
    ax2.bar([f"{row['rate_hz']:g} Hz" for row in rows], conv, color="#8c564b")
    ax2.set_ylabel("convergence time (s)", fontsize=8)
    ax2.tick_params(labelsize=8)
    ax2.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return fig


def full_model_figure(residuals: dict, title: str) -> Figure:
    """Record-mean error per record before (open) and after (filled) full-model compensation,
    accelerometers (mg) above, gyros (deg/h) below, |error| on a log scale."""
    recs = residuals["records"]
    fig, axs = _fig(10.5, 5.4, 2, 1, margins=(0.8, 0.15, 1.3, 0.45))
    x = np.arange(len(recs))
    before = np.abs(np.array([r["before"] for r in recs], float)).reshape(-1, 6)
    after = np.abs(np.array([r["after"] for r in recs], float)).reshape(-1, 6)
    floor = 1e-3
    for row, (off, name, unit) in enumerate(((0, "accelerometer", residuals["units"]["accel"]),
                                             (3, "gyro", residuals["units"]["gyro"]))):
        ax = axs[row, 0]
        for i, (axis, color) in enumerate(zip(AXES, COLORS)):
            dx = (i - 1) * 0.2
            ax.plot(x + dx, np.maximum(before[:, off + i], floor), "o", mfc="none", color=color,
                    ms=5, label=f"{axis} before")
            ax.plot(x + dx, np.maximum(after[:, off + i], floor), "o", color=color, ms=4,
                    label=f"{axis} after")
        ax.set_yscale("log")
        ax.set_ylabel(f"{name} |error| ({unit})", fontsize=8)
        ax.grid(axis="y", which="both", alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.set_xticks(x, [r["label"] if row else "" for r in recs], rotation=90 if len(recs) > 12
                      else 0, fontsize=6 if len(recs) > 12 else 8)
        ax.set_xlim(-0.6, len(recs) - 0.4)
    axs[1, 0].legend(fontsize=7, ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.45 if
                     len(recs) > 12 else -0.15))
    fig.suptitle(title + f" (|error| below {floor:g} drawn at {floor:g})", fontsize=10)
    return fig


FIGURES = {"convergence": convergence_figure, "temperature": temperature_figure,
           "allan": allan_figure, "repeatability": repeatability_figure, "rates": rate_figure,
           "warm_start": warm_start_figure, "full_model": full_model_figure}
