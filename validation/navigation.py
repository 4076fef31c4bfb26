"""Field navigator against simulated truth: accuracy, honesty of its sigma, outages, PDOP gating.

The `short` scenario (600 s: parked 60 s, then a 20 s outage, a 40 s PDOP-7 stretch with a
15 m jump, a 30 s outage, turns and a stop; GPS 2 Hz, IMU 20 Hz polled by default) is driven
with new IMU and GPS noise per seed and navigated twice: case 2 (PDOP gate 5) and case 1 (no
gate). Goals (printed with PASS/FAIL; the numbers are what they are):
  1. where GPS is good (fix, PDOP <= 5): fused horizontal RMS <= 0.95 x the raw fixes' and
     <= 3 m, per drive;
  2. horizontal error inside the filter's own 3-sigma ellipse at >= 95 % of rows, on average;
  3. each coasting outage's maximum error against the error budget's 95 % radius, and
     <= 50 m (20 s) / <= 120 m (30 s) at 20 Hz polled;
  4. after GPS returns: sigma settled within 5 s and error back within 5 m within 3 s in
     >= 90 % of outages;
  5. on the PDOP > 5 stretch: gated error <= 0.5 x the raw fixes' error.
A second, shorter campaign at 133 Hz continuous shows the smaller outage budget. A third drives
the same road with the second receiver model (`short-constellation`: satellites rising and
setting, HDOP 0.9-2.3 where fixes are used, errors on three time scales with jumps, correlated
Doppler), which the navigator's model was not made from, navigated with the defaults; its goal,
per drive: heading error max <= 15 deg and >= 95 % of rows inside the filter's own 3-sigma for
position and for heading.

    python validation/navigation.py [--seeds 25] [--seeds-133 5] [--seeds-b 25] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from labkit.flows.field_data import field_data_from_scenario
from labkit.nav.loose import NavOptions, navigate


def run_seed(seed, rate_hz=20.0, polled=True):
    data = field_data_from_scenario("short", seed=seed, imu_rate_hz=rate_hz, polled=polled)
    r2 = navigate(data, NavOptions(pdop_max=5.0)).truth_eval
    r1 = navigate(data, NavOptions(pdop_max=math.inf)).truth_eval
    return r2, r1


def campaign(seeds, rate_hz, polled, label):
    rows, outages = [], []
    print(f"\n== {label}: {len(seeds)} drives ==")
    print(f"{'seed':>5}{'rms m':>8}{'raw m':>8}{'ratio':>7}{'in 3s %':>9}{'NEES':>7}"
          f"{'spike c2':>10}{'spike c1':>10}{'spike raw':>11}")
    for s in seeds:
        r2, r1 = run_seed(s, rate_hz, polled)
        row = {"seed": s, "rms": r2["rms_h_good_m"], "raw": r2["raw_rms_h_good_m"],
               "ratio": r2["ratio_to_raw"], "inside": r2["inside_3sigma_h"],
               "nees": r2["nees_pos_mean"], "spike2": r2.get("spike_rms_h_m"),
               "spike1": r1.get("spike_rms_h_m"), "spike_raw": r2.get("spike_raw_rms_h_m")}
        rows.append(row)
        print(f"{s:>5}{row['rms']:>8.2f}{row['raw']:>8.2f}{row['ratio']:>7.2f}"
              f"{100 * row['inside']:>9.1f}{row['nees']:>7.2f}{row['spike2']:>10.2f}"
              f"{row['spike1']:>10.2f}{row['spike_raw']:>11.2f}")
        for o in r2["outages"]:
            outages.append({"seed": s, **{k: v for k, v in o.items() if k != "budget_terms_m"},
                            "terms": o["budget_terms_m"]})
    print(f"\n{'seed':>5}{'kind':>8}{'dur s':>7}{'budget 1s':>11}{'budget 95%':>12}"
          f"{'filter 95%':>12}{'max err':>9}{'settle s':>10}{'<=5 m s':>9}")
    for o in outages:
        def f(v, w=10):
            return f"{v:>{w}.1f}" if v is not None else f"{'-':>{w}}"
        print(f"{o['seed']:>5}{o['kind']:>8}{o['duration_s']:>7.1f}{f(o['budget_sigma_m'], 11)}"
              f"{f(o['budget_r95_m'], 12)}{f(o['filter_r95_end_m'], 12)}{f(o['max_error_h_m'], 9)}"
              f"{f(o['settle_s'])}{f(o['back_within_5m_s'], 9)}")
    return rows, outages


def campaign_receiver_b(seeds):
    """The second receiver, the navigator's defaults: heading and coverage per drive."""
    print(f"\n== second receiver (short-constellation), IMU 20 Hz polled: {len(seeds)} drives ==")
    print(f"{'seed':>5}{'rms m':>8}{'raw m':>8}{'in 3s pos %':>13}{'yaw max deg':>13}"
          f"{'in 3s yaw %':>13}{'NEES pos/3':>12}{'NEES vel/3':>12}{'NEES yaw':>10}  goal")
    rows = []
    for s in seeds:
        data = field_data_from_scenario("short-constellation", seed=s)
        te = navigate(data).truth_eval
        ok = (te["max_error_yaw_deg"] <= 15.0 and te["inside_3sigma_yaw"] >= 0.95
              and te["inside_3sigma_h"] >= 0.95)
        rows.append({"seed": s, "rms": te["rms_h_good_m"], "raw": te["raw_rms_h_good_m"],
                     "inside_pos": te["inside_3sigma_h"], "yaw_max": te["max_error_yaw_deg"],
                     "inside_yaw": te["inside_3sigma_yaw"], "nees_pos": te["nees_pos_mean"] / 3,
                     "nees_vel": te["nees_vel_mean"] / 3, "nees_yaw": te["nees_yaw_mean"],
                     "pass": ok})
        r = rows[-1]
        print(f"{s:>5}{r['rms']:>8.2f}{r['raw']:>8.2f}{100 * r['inside_pos']:>13.1f}"
              f"{r['yaw_max']:>13.2f}{100 * r['inside_yaw']:>13.1f}{r['nees_pos']:>12.2f}"
              f"{r['nees_vel']:>12.2f}{r['nees_yaw']:>10.2f}  {'PASS' if ok else 'FAIL'}")
    return rows


def budget_table(outages):
    """Mean budget terms per coasting outage length (metres, 1 sigma per axis)."""
    out = {}
    for o in outages:
        if o["kind"] != "no fix":
            continue
        key = int(round(o["duration_s"] / 10.0) * 10)
        out.setdefault(key, []).append(o)
    summary = {}
    for key, group in sorted(out.items()):
        terms = {k: float(np.mean([g["terms"][k] for g in group])) for k in group[0]["terms"]}
        summary[key] = {"n": len(group),
                        "budget_sigma_m": float(np.mean([g["budget_sigma_m"] for g in group])),
                        "budget_r95_m": float(np.mean([g["budget_r95_m"] for g in group])),
                        "measured_max_m": float(max(g["max_error_h_m"] for g in group)),
                        "measured_p95_m": float(np.percentile([g["max_error_h_m"] for g in group],
                                                              95)),
                        "inside_budget_r95": float(np.mean([g["max_error_h_m"] <= g["budget_r95_m"]
                                                            for g in group])),
                        "terms_m": terms}
    return summary


def verdicts(rows, outages, budgets):
    v = {}
    v["1 rms <= 0.95 raw and <= 3 m per drive"] = all(
        r["ratio"] <= 0.95 and r["rms"] <= 3.0 for r in rows)
    v["2 inside 3-sigma >= 95 % on average"] = float(np.mean([r["inside"] for r in rows])) >= 0.95
    lim = {20: 50.0, 30: 120.0}
    v["3 outage maxima <= 50 m (20 s), <= 120 m (30 s)"] = all(
        b["measured_max_m"] <= lim.get(k, math.inf) for k, b in budgets.items())
    ret = [o for o in outages if o["t_return_s"] is not None]
    settle = [o["settle_s"] is not None and o["settle_s"] < 5.0 for o in ret]
    back = [o["back_within_5m_s"] is not None and o["back_within_5m_s"] <= 3.0 for o in ret]
    v["4 settle < 5 s and back within 5 m in 3 s (>= 90 %)"] = (
        np.mean(settle) >= 0.9 and np.mean(back) >= 0.9)
    v["5 gated spike error <= 0.5 raw"] = all(r["spike2"] <= 0.5 * r["spike_raw"] for r in rows)
    return {k: bool(ok) for k, ok in v.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=25)
    ap.add_argument("--seeds-133", type=int, default=5)
    ap.add_argument("--seeds-b", type=int, default=25)
    ap.add_argument("--json", help="also write the numbers to this file")
    a = ap.parse_args(argv)
    rows_b = campaign_receiver_b(list(range(1, a.seeds_b + 1)))
    rows, outages = campaign(list(range(1, a.seeds + 1)), 20.0, True, "IMU 20 Hz polled")
    budgets = budget_table(outages)
    rows133, out133 = campaign(list(range(101, 101 + a.seeds_133)), 133.0, False,
                               "IMU 133 Hz continuous")
    budgets133 = budget_table(out133)
    print("\n== outage budgets (mean over drives; 1-sigma per axis, terms in metres) ==")
    for label, b in (("20 Hz polled", budgets), ("133 Hz continuous", budgets133)):
        for k, d in b.items():
            terms = ", ".join(f"{n} {v:.1f}" for n, v in d["terms_m"].items())
            print(f"{label:>18} ~{k:>2} s: budget 1s {d['budget_sigma_m']:.1f} m, 95 % "
                  f"{d['budget_r95_m']:.1f} m; measured max {d['measured_max_m']:.1f} m "
                  f"(p95 {d['measured_p95_m']:.1f}), inside budget 95 %: "
                  f"{100 * d['inside_budget_r95']:.0f} %  [{terms}]")
    print("\n== PDOP > 5 stretch, horizontal RMS against truth (mean over drives) ==")
    print(f"  raw fixes {np.mean([r['spike_raw'] for r in rows]):.2f} m | case 1 (all fixes) "
          f"{np.mean([r['spike1'] for r in rows]):.2f} m | case 2 (PDOP <= 5) "
          f"{np.mean([r['spike2'] for r in rows]):.2f} m")
    mean_inside = float(np.mean([r["inside"] for r in rows]))
    print(f"\nmean inside 3-sigma {100 * mean_inside:.1f} %, mean NEES "
          f"{np.mean([r['nees'] for r in rows]):.2f} (3 states), median rms "
          f"{np.median([r['rms'] for r in rows]):.2f} m, ratio to raw "
          f"{min(r['ratio'] for r in rows):.2f}-{max(r['ratio'] for r in rows):.2f}")
    v = verdicts(rows, outages, budgets)
    if rows_b:
        v["6 second receiver: yaw max <= 15 deg, >= 95 % inside 3-sigma (pos, yaw), per drive"] = \
            all(r["pass"] for r in rows_b)
    for k, ok in v.items():
        print(f"{'PASS' if ok else 'FAIL'}  {k}")
    doc = {"drives_20hz": rows, "outages_20hz": outages, "budgets_20hz": budgets,
           "drives_receiver_b": rows_b,
           "drives_133hz": rows133, "budgets_133hz": budgets133, "verdicts": v,
           "mean_inside_3sigma": mean_inside}
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1, default=float)
    print(json.dumps({"verdicts": v, "mean_inside_3sigma": mean_inside,
                      "median_rms_h_m": float(np.median([r["rms"] for r in rows]))}))
    return 0 if all(v.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
