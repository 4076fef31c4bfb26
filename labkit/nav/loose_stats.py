"""What the field navigator's raw output means: trajectory and epoch tables, outages (thesis table
4.10), segments (table 4.9), a summary, and, for simulated drives, errors against the truth."""
from __future__ import annotations

import math

import numpy as np

from labkit.core.jsonconv import to_jsonable
from labkit.nav import strapdown

SETTLE_FACTOR = 1.5        # sigma has settled once back within this factor of its pre-gap level
MIN_GAP_S = 2.0            # shorter runs without a position update are not outages
R95_2D = math.sqrt(-2.0 * math.log(0.05))   # 95 % radius of a circular 2-D Gaussian, in sigma


def build_result(data, options, init, out, gin, k_polled):
    from labkit.nav.loose import NavResult

    (_, _, ht, hx, hsd, hpp, innov, innov_var, resid, nis, rejected, k2, nhc, xf, uf, Pf) = out
    g = data.gps
    live = (g.t_s > init.t_s) & (g.t_s <= ht[-1])      # the epochs the filter went through
    used_pos = gin.use_pos & live & ~rejected[:, 0]
    used_vel = gin.use_vel & live & ~rejected[:, 1]
    traj = {
        "t_s": ht, "lat_deg": np.degrees(hx[:, 0]), "lon_deg": np.degrees(hx[:, 1]),
        "h_m": hx[:, 2], "vel_ned_mps": hx[:, 3:6], "roll_deg": np.degrees(hx[:, 6]),
        "pitch_deg": np.degrees(hx[:, 7]), "yaw_deg": np.degrees(hx[:, 8]) % 360.0,
        "sigma_ned_m": np.sqrt(np.maximum(hpp[:, [0, 3, 5]], 0.0)), "cov_ne_m2": hpp[:, 1],
        "pos_cov_m2": hpp, "sigma_vel_mps": hsd[:, 3:6], "sigma_att_deg": np.degrees(hsd[:, 6:9]),
        "accel_bias_mps2": hx[:, 9:12], "accel_bias_sigma_mps2": hsd[:, 9:12],
        "gyro_drift_dps": np.degrees(hx[:, 12:15]), "gyro_drift_sigma_dps": np.degrees(hsd[:, 12:15]),
        "gps_error_state": hx[:, [15, 16, 17, 18, 19, 20, 22, 23, 24]],
        "mount_yaw_deg": np.degrees(hx[:, 21]), "mount_yaw_sigma_deg": np.degrees(hsd[:, 21]),
        "gps_used": rows_with_updates(ht, g.t_s, used_pos),
    }
    epochs = {"t_s": g.t_s, "has_fix": gin.fix, "pdop": gin.pdop, "hdop": gin.hdop,
              "vdop": gin.vdop, "dop_source": gin.dop_source, "n_sats": g.n_sats,
              "used_pos": used_pos, "used_vel": used_vel,
              "rejected_pos": rejected[:, 0] & live, "rejected_vel": rejected[:, 1] & live,
              "innovation": innov, "innovation_sigma": np.sqrt(innov_var), "residual": resid,
              "nis": nis, "noise_scale": np.sqrt(k2)}
    q, _ = options.noise_psd(data)
    outages = find_outages(traj, epochs, init.t_s, q, options.gate_velocity)
    segments = make_segments(traj, outages, options.segments_s)
    for s in segments:
        s.update(segment_stats(epochs, s["t0_s"], s["t1_s"]))
    summary = summarise(data, options, init, traj, epochs, outages, xf, Pf, k_polled)
    summary["nonholonomic"] = {"applied": int(nhc[0]), "rejected": int(nhc[1]),
                               "nis_mean": float(nhc[2] / nhc[0]) if nhc[0] else None,
                               "mount_yaw_deg": float(np.degrees(uf[6])),
                               "mount_yaw_sigma_deg": float(np.degrees(math.sqrt(Pf[21, 21])))}
    res = NavResult(traj, epochs, outages, segments, summary, to_jsonable(options),
                    meta=dict(data.meta))
    if data.truth is not None:
        res.truth_eval = evaluate_against_truth(res, data, options)
        summary["truth"] = {k: v for k, v in res.truth_eval.items() if not isinstance(v, np.ndarray)}
    return res


def rows_with_updates(t_rows, t_epochs, used):
    """Per trajectory row: a position fix was used since the row before (or at it)."""
    k = np.searchsorted(t_rows, np.asarray(t_epochs)[used], side="left")
    flag = np.zeros(t_rows.size, bool)
    flag[np.clip(k, 0, t_rows.size - 1)[k < t_rows.size]] = True
    return flag


def find_outages(traj, epochs, t_start, q, gate_velocity=False):
    """Runs of epochs without a position update (no fix, gated or rejected), with the error
    budget the filter's state predicts for the gap, its own 95 % radius at the return, and the
    measured gap: how far the first fix after it lies from the filter's prediction."""
    t = epochs["t_s"]
    live = (t > t_start) & (t <= traj["t_s"][-1])
    used = epochs["used_pos"]
    idx = np.flatnonzero(live)
    out, i = [], 0
    sig_h = np.hypot(traj["sigma_ned_m"][:, 0], traj["sigma_ned_m"][:, 1])
    while i < idx.size:
        if used[idx[i]]:
            i += 1
            continue
        j = i
        while j < idx.size and not used[idx[j]]:
            j += 1
        prev = idx[i - 1] if i > 0 else None
        t_last = float(t[prev]) if prev is not None else float(t_start)
        t_ret = float(t[idx[j]]) if j < idx.size else None
        run = idx[i:j]
        end = t_ret if t_ret is not None else float(t[run[-1]])
        if end - t_last >= MIN_GAP_S:
            nofix = ~epochs["has_fix"][run]
            rej = epochs["rejected_pos"][run]
            kind = ("no fix" if nofix.all() else "rejected" if rej[~nofix].all() else
                    "gated" if not nofix.any() and not rej.any() else "mixed")
            o = {"t_last_s": t_last, "t_return_s": t_ret, "duration_s": end - t_last,
                 "kind": kind, "max_pdop": float(np.nanmax(epochs["pdop"][run]))
                 if (~nofix).any() else None}
            before = (traj["t_s"] >= t_last - 10.0) & (traj["t_s"] <= t_last)
            s0 = float(np.median(sig_h[before])) if before.any() else float("nan")
            at = np.flatnonzero(traj["t_s"] <= t_last)
            o["sigma_h_start_m"] = s0
            o["sigma_h_end_m"] = float(sig_h[at[-1] if t_ret is None else
                                             np.searchsorted(traj["t_s"], t_ret) - 1]) \
                if at.size else float("nan")
            o["filter_r95_end_m"] = R95_2D * o["sigma_h_end_m"] / math.sqrt(2)
            o.update(gap_budget(traj, t_last, end, q, kind == "no fix" or gate_velocity))
            o["measured_gap_m"] = None
            if t_ret is not None:
                y = epochs["innovation"][idx[j], :2]
                if np.isfinite(y).all():
                    o["measured_gap_m"] = float(math.hypot(*y))
            o["settle_s"] = None
            if t_ret is not None:
                o["settle_s"] = _settle_time(traj, before, t_ret)
            out.append(o)
        i = j
    return out


def gap_budget(traj, a, b, q, coasting):
    """The error budget of a gap from the filter's state at its start: 1-sigma per axis, the
    95 % radius and the terms. Without any fix the filter coasts; when the velocity is kept
    (a gated stretch) the budget is the filter's own radius."""
    i0 = int(np.flatnonzero(traj["t_s"] <= a)[-1]) if (traj["t_s"] <= a).any() else 0
    sp0 = math.hypot(*traj["sigma_ned_m"][i0, :2]) / math.sqrt(2)
    sv0 = math.hypot(*traj["sigma_vel_mps"][i0, :2]) / math.sqrt(2)
    stilt = math.radians(math.hypot(*traj["sigma_att_deg"][i0, :2]) / math.sqrt(2))
    sba = math.hypot(*traj["accel_bias_sigma_mps2"][i0, :2]) / math.sqrt(2)
    sbg = math.radians(math.hypot(*traj["gyro_drift_sigma_dps"][i0, :2]) / math.sqrt(2))
    s1, terms = outage_budget(sp0, sv0, stilt, sba, sbg, q[0], q[1], b - a)
    if not coasting:
        return {"budget_sigma_m": None, "budget_r95_m": None, "budget_terms_m": None}
    return {"budget_sigma_m": s1, "budget_r95_m": R95_2D * s1, "budget_terms_m": terms}


def _settle_time(traj, before, t_ret):
    """Seconds after the return until the horizontal velocity and tilt sigmas are back within
    SETTLE_FACTOR of their level before the gap (position collapses at the first fix anyway)."""
    if not before.any():
        return None
    sv = np.hypot(traj["sigma_vel_mps"][:, 0], traj["sigma_vel_mps"][:, 1])
    st = np.hypot(traj["sigma_att_deg"][:, 0], traj["sigma_att_deg"][:, 1])
    ok = ((traj["t_s"] >= t_ret) & (sv <= SETTLE_FACTOR * np.median(sv[before]))
          & (st <= SETTLE_FACTOR * np.median(st[before])))
    idx = np.flatnonzero(ok)
    return float(traj["t_s"][idx[0]] - t_ret) if idx.size else None


def _turning(traj, rate_dps=2.0):
    t = traj["t_s"]
    yaw = np.unwrap(np.radians(traj["yaw_deg"]))
    rate = np.degrees(np.gradient(yaw, t)) if t.size > 2 else np.zeros_like(t)
    k = max(1, int(round(2.0 / max(np.median(np.diff(t)), 1e-3))))
    rate = np.convolve(rate, np.ones(k) / k, mode="same")
    speed = np.hypot(traj["vel_ned_mps"][:, 0], traj["vel_ned_mps"][:, 1])
    return (np.abs(rate) > rate_dps) & (speed > 1.0)


def _runs(mask):
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def make_segments(traj, outages, given=None, min_len_s=10.0):
    """Segments between outages and turns (or the given (t0, t1) list), labelled by kind."""
    t = traj["t_s"]
    t0, t1 = float(t[0]), float(t[-1])
    if given:
        spans = [(float(a), float(b)) for a, b in given]
    else:
        cuts = {t0, t1}
        for o in outages:
            cuts.add(o["t_last_s"])
            if o["t_return_s"] is not None:
                cuts.add(o["t_return_s"])
        turn = _turning(traj)
        for a, b in _runs(turn):
            if t[b] - t[a] >= 3.0:
                cuts.update((float(t[a]), float(t[b])))
        edges = sorted(c for c in cuts if t0 <= c <= t1)
        merged = [edges[0]]
        for e in edges[1:]:
            if e - merged[-1] >= min_len_s or e == edges[-1]:
                merged.append(e)
        if len(merged) > 2 and merged[-1] - merged[-2] < min_len_s:
            del merged[-2]
        spans = list(zip(merged[:-1], merged[1:]))
    turn = _turning(traj)
    speed = np.hypot(traj["vel_ned_mps"][:, 0], traj["vel_ned_mps"][:, 1])
    segs = []
    for n, (a, b) in enumerate(spans):
        sel = (t >= a) & (t < b)
        gap = sum(max(0.0, min(b, o["t_return_s"] or b) - max(a, o["t_last_s"])) for o in outages)
        if gap > 0.5 * (b - a):
            kind = "outage"
        elif sel.any() and turn[sel].mean() > 0.5:
            kind = "turn"
        elif sel.any() and np.median(speed[sel]) < 0.5:
            kind = "stopped"
        else:
            kind = "straight"
        segs.append({"name": f"S{n + 1}", "t0_s": a, "t1_s": b, "kind": kind})
    return segs


def segment_stats(epochs, t0, t1):
    """Residual (fix minus fused antenna) mean and std per N, E, D over the segment's fixes."""
    t = epochs["t_s"]
    sel = (t >= t0) & (t < t1) & epochs["has_fix"] & np.isfinite(epochs["residual"][:, 0])
    r = epochs["residual"][sel, :3]
    keys = ("north", "east", "down")
    d = {"n_fixes": int(sel.sum()), "n_used": int((sel & epochs["used_pos"]).sum())}
    for i, k in enumerate(keys):
        d[f"mean_{k}_m"] = float(r[:, i].mean()) if r.size else None
        d[f"std_{k}_m"] = float(r[:, i].std(ddof=1)) if r.shape[0] > 1 else None
    return d


def _finite_stats(r):
    """{mean, std} of the finite values of r, None if there are none (never NaN)."""
    r = r[np.isfinite(r)]
    return {"mean": float(r.mean()), "std": float(r.std())} if r.size else None


def summarise(data, options, init, traj, epochs, outages, xf, Pf, k_polled):
    sd = np.sqrt(np.diag(Pf))
    used = epochs["used_pos"]
    r = epochs["residual"][used]
    res_stats = {k: _finite_stats(r[:, i]) for i, k in enumerate(("north_m", "east_m", "down_m"))}
    nis = epochs["nis"][np.isfinite(epochs["nis"])]
    sig_h = np.hypot(traj["sigma_ned_m"][:, 0], traj["sigma_ned_m"][:, 1])
    live = epochs["t_s"] > init.t_s
    fixes = epochs["has_fix"] & live
    k = epochs["noise_scale"][fixes]
    static = init.static_period_s
    return to_jsonable({
        "start_s": init.t_s, "end_s": float(traj["t_s"][-1]),
        "duration_s": float(traj["t_s"][-1] - init.t_s),
        "imu_samples": int(data.imu.t_s.size - init.index),
        "imu_rate_hz": data.imu.nominal_rate_hz, "imu_polled": data.imu.polled,
        "noise_scale_polled": k_polled,
        "gps_epochs": int(epochs["t_s"].size), "gps_fixes": int(epochs["has_fix"].sum()),
        "position_updates": int(used.sum()), "velocity_updates": int(epochs["used_vel"].sum()),
        "gated_position": int((fixes & ~used & ~epochs["rejected_pos"]).sum()),
        "rejected_position": int(epochs["rejected_pos"].sum()),
        "rejected_velocity": int(epochs["rejected_vel"].sum()),
        "dops_modelled": int((fixes & (epochs["dop_source"] == 1)).sum()),
        "dops_missing": int((fixes & (epochs["dop_source"] == 2)).sum()),
        "pdop_max": options.pdop_max, "gate_velocity": options.gate_velocity,
        "case": 1 if not math.isfinite(options.pdop_max) else 2,
        "static": None if static is None else {
            "t0_s": static[0], "t1_s": static[1], "duration_s": static[1] - static[0],
            "source": init.static_source},
        "gps_noise_scale": {
            "estimated": bool(options.estimate_gps_noise),
            "position_median": float(np.median(k[:, 0])) if k.size else 1.0,
            "velocity_median": float(np.median(k[:, 1])) if k.size else 1.0,
            "position_max": float(k[:, 0].max()) if k.size else 1.0,
            "velocity_max": float(k[:, 1].max()) if k.size else 1.0},
        "initial": {"attitude_source": init.attitude_source, "bias_source": init.bias_source,
                    "static_period_s": init.static_period_s, "heading": init.heading,
                    "attitude_deg": np.degrees(init.x[6:9]),
                    "attitude_sigma_deg": np.degrees(np.sqrt(np.diag(init.P)[6:9])),
                    "notes": init.notes},
        "final": {"accel_bias_mps2": xf[9:12], "accel_bias_sigma_mps2": sd[9:12],
                  "gyro_drift_dps": np.degrees(xf[12:15]),
                  "gyro_drift_sigma_dps": np.degrees(sd[12:15])},
        "residuals_used": res_stats, "nis_mean": float(nis.mean()) if nis.size else None,
        "sigma_h_median_m": float(np.median(sig_h)),
        "outages": len(outages),
    })


def outage_budget(sigma_p0, sigma_v0, sigma_tilt, sigma_ba, sigma_bg, q_accel, q_gyro, T, g=9.78):
    """Horizontal position error 1-sigma per axis after coasting T seconds (each term in
    quadrature): initial position, velocity x T, tilt g T^2/2, accel bias T^2/2, gyro drift
    g T^3/6, velocity random walk q_a T^3/3, attitude random walk g^2 q_g T^5/20."""
    terms = {"position": sigma_p0, "velocity": sigma_v0 * T, "tilt": g * sigma_tilt * T**2 / 2,
             "accel_bias": sigma_ba * T**2 / 2, "gyro_drift": g * sigma_bg * T**3 / 6,
             "vrw": math.sqrt(q_accel * T**3 / 3), "arw": math.sqrt(g * g * q_gyro * T**5 / 20)}
    return math.sqrt(sum(v * v for v in terms.values())), terms


def evaluate_against_truth(res, data, options):
    """Errors of the fused IMU position against the simulation truth, per row and per outage."""
    tr = res.trajectory
    t = tr["t_s"]
    truth = data.truth.world.state(t)
    est = np.column_stack([np.radians(tr["lat_deg"]), np.radians(tr["lon_deg"]), tr["h_m"],
                           tr["vel_ned_mps"], np.radians(tr["roll_deg"]),
                           np.radians(tr["pitch_deg"]), np.radians(tr["yaw_deg"])])
    err = strapdown.nav_errors(est, truth.nav_vector())
    e = err[:, :3]
    c = tr["pos_cov_m2"]
    cov = np.stack([np.stack([c[:, 0], c[:, 1], c[:, 2]], -1),
                    np.stack([c[:, 1], c[:, 3], c[:, 4]], -1),
                    np.stack([c[:, 2], c[:, 4], c[:, 5]], -1)], -2)
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])
    d2 = np.einsum("ni,ni->n", e[:, :2], np.linalg.solve(cov[:, :2, :2], e[:, :2, None])[..., 0])
    eh = np.hypot(e[:, 0], e[:, 1])
    ge = data.truth.gps
    good_epoch = ge.has_fix & (ge.pdop <= 5.0)
    k = np.clip(np.searchsorted(ge.t_s, t, side="right") - 1, 0, ge.t_s.size - 1)
    good_row = good_epoch[k] & (t - ge.t_s[k] < 1.0)
    live = ge.t_s > t[0]
    raw_h = np.hypot(ge.error_ned_m[:, 0], ge.error_ned_m[:, 1])
    raw_good = raw_h[good_epoch & live]
    spike_row = ge.in_spike[k] & (t - ge.t_s[k] < 1.0)
    out = {
        "error_ned_m": e, "error_h_m": eh, "nees_pos": nees, "mahal2_h": d2,
        "good_gps_row": good_row,
        "rms_h_good_m": float(np.sqrt(np.mean(eh[good_row] ** 2))) if good_row.any() else None,
        "raw_rms_h_good_m": float(np.sqrt(np.mean(raw_good**2))) if raw_good.size else None,
        "inside_3sigma_h": float(np.mean(d2 <= 9.0)),
        "inside_3sigma_h_good": float(np.mean(d2[good_row] <= 9.0)) if good_row.any() else None,
        "nees_pos_mean": float(np.mean(nees)),
        "max_error_h_m": float(eh.max()),
    }
    if out["rms_h_good_m"] and out["raw_rms_h_good_m"]:
        out["ratio_to_raw"] = out["rms_h_good_m"] / out["raw_rms_h_good_m"]
    if spike_row.any():
        out["spike_rms_h_m"] = float(np.sqrt(np.mean(eh[spike_row] ** 2)))
        sp = ge.in_spike & live
        out["spike_raw_rms_h_m"] = float(np.sqrt(np.mean(raw_h[sp] ** 2)))
    # heading: the yaw error on the circle against the filter's yaw sigma
    ey = err[:, 8]
    sy = np.radians(tr["sigma_att_deg"][:, 2])
    out["error_yaw_deg"] = np.degrees(ey)
    out["max_error_yaw_deg"] = float(np.degrees(np.abs(ey)).max())
    out["inside_3sigma_yaw"] = float(np.mean(np.abs(ey) <= 3.0 * sy))
    out["nees_yaw_mean"] = float(np.mean((ey / sy) ** 2))
    # velocity (per-axis sigmas: the diagonal of its covariance)
    ev = err[:, 3:6]
    nv = (ev / np.maximum(tr["sigma_vel_mps"], 1e-9)) ** 2
    out["nees_vel_mean"] = float(np.mean(nv.sum(1)))
    out["inside_3sigma_vel_h"] = float(np.mean(nv[:, :2].sum(1) <= 9.0))
    bg = np.asarray(data.truth.gyro_bias_dps, float)
    if np.isfinite(bg).all():
        out["final_gyro_drift_error_dps"] = tr["gyro_drift_dps"][-1] - bg
    per = []
    for o in res.outages:
        a, b = o["t_last_s"], o["t_return_s"] or float(t[-1])
        inside = (t >= a) & (t <= b)
        p = {k: o[k] for k in ("t_last_s", "t_return_s", "kind", "budget_sigma_m",
                               "budget_r95_m", "budget_terms_m", "filter_r95_end_m",
                               "measured_gap_m", "settle_s")}
        p.update(duration_s=b - a, back_within_5m_s=None,
                 max_error_h_m=float(eh[inside].max()) if inside.any() else None)
        if o["t_return_s"] is not None:
            after = np.flatnonzero((t >= o["t_return_s"]) & (eh <= 5.0))
            if after.size:
                p["back_within_5m_s"] = float(t[after[0]] - o["t_return_s"])
        per.append(p)
    out["outages"] = per
    return out
