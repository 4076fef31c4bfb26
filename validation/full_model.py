"""Full-model calibration over simulated units with random error parameters, on the shipped
procedures, scored against the injected truth.

Each unit draws its scale factors, misalignments, quadratic non-linearity, turn-on biases and
mounting rotation at random (sizes below), keeps the data-sheet noise (ARW 4.5 deg/sqrt(h), VRW
1 m/s/sqrt(h)), the simulator's bias instability, output low-pass and quantisation, and runs each
procedure's plan (labkit check's timeline, moves and waits included) through the simulator's
physics: World with held gimbals and SensorProcess at 133 Hz, continuous.

Printed per procedure: z-scores (estimate - truth) / sigma per parameter over the units (mean and
std), the batch sigma against the Cramer-Rao bound of the same design (1 s blocks, true noise),
the batch/filter agreement, and the goals of docs/calibration.md with PASS or FAIL and the
numbers. The last line is JSON.

    python validation/full_model.py [--units 300] [--filter-units 50] [--crb-units 20]
                                    [--procedures full_cal,...] [--seed 1]

300 units make the sampling sd of a z mean 0.058 and of a z std 0.041, so the goals' bounds
(|mean| < 0.3, std in [0.8, 1.25]) sit 5 sd away from a correct estimator; the filter and the
bound are costlier and are computed on the first units only.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from labkit.calib import batch, fullmodel as fm, fullmodel_filter
from labkit.calib.data import CalibInput
from labkit.calib.filter import calibrate
from labkit.testing.fullmodel_synth import Piece, simulate
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan
from labkit.sim.imu_errors import ImuErrorModel

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {"six_position": fm.STATIC_GROUPS, "multi_position": fm.STATIC_GROUPS,
          "rate_transfer": fm.FULL_GROUPS, "full_cal": fm.FULL_GROUPS}
NOISE = batch.NoiseConfig()      # the estimator's bias-instability model: labkit's default


def plan_pieces(plan) -> list[Piece]:
    """The plan's timeline as held table states; moves are taken as instant at their step's
    start (the sensor output during a move is never recorded)."""
    ang = {"outer": 0.0, "middle": 0.0, "inner": 0.0}
    rate = 0.0
    pieces, t = [], 0.0
    for s in plan.steps:
        dur = s.expected_s
        if s.kind == "position":
            ang.update(dict(s.targets_deg))
        elif s.kind == "rate":
            if s.axis != "outer":
                raise SystemExit("only outer-axis rates are simulated here")
            rate = s.rate_dps
        elif s.kind in ("stop", "servo") and rate:
            rate = 0.0
        if s.kind == "record":
            o, m, i = s.reference.attitude_deg
            ang = {"outer": ang["outer"] if o is None else o,
                   "middle": ang["middle"] if m is None else m,
                   "inner": ang["inner"] if i is None else i}
        label = s.label if s.kind == "record" else None
        if dur > 0:
            pieces.append(Piece(t, t + dur, (ang["outer"], ang["middle"], ang["inner"]), rate,
                                label))
            ang["outer"] += rate * dur
        t += dur
    return pieces


def random_unit(rng):
    """Error parameters of one unit: data-sheet-sized, signs at random."""
    model = ImuErrorModel.from_mapping({
        "bias_accel_mps2": rng.normal(0, 0.04, 3), "bias_gyro_dps": rng.normal(0, 0.3, 3),
        "scale_factor_accel": rng.normal(0, 0.004, 3), "scale_factor_gyro": rng.normal(0, 0.004, 3),
        "misalignment_accel_rad": rng.normal(0, 1e-3, 6),
        "misalignment_gyro_rad": rng.normal(0, 1e-3, 6),
        "nonlinearity_accel_fs": rng.uniform(-0.01, 0.01),
        "nonlinearity_gyro_fs": rng.uniform(-0.003, 0.003)})
    mount = tuple(np.deg2rad(rng.normal(0, 0.3, 3)))
    return model, mount


def true_noise(truth):
    psd = np.array([truth["vrw_mps_rthz"] ** 2] * 3
                   + [math.radians(truth["arw_dps_rthz"]) ** 2] * 3)
    cfg = batch.NoiseConfig(truth["bias_instability_accel_mps2"],
                            truth["bias_instability_gyro_dps"], truth["bias_corr_time_s"])
    return psd, cfg


def single_position(unit, label="up_mz"):
    """labkit's 15-state filter on the level record alone (the one-orientation calibration)."""
    seg = next(s for s in unit.data.segments if s.label == label)
    d = unit.data
    sel = (d.t_s >= seg.t_start_s) & (d.t_s <= seg.t_end_s)
    one = CalibInput(t_s=d.t_s[sel], rate_dps=d.rate_dps[sel], accel_mps2=d.accel_mps2[sel],
                     segments=[seg], site=d.site, nominal_rate_hz=d.nominal_rate_hz)
    return calibrate(one).accel_bias_mps2


def run_unit(name, plan, pieces, rng, seed, with_filter=True, with_crb=True):
    model, mount = random_unit(rng)
    unit = simulate(pieces, model, seed=seed, mount_misalignment_rad=mount)
    groups = GROUPS[name]
    truth = fm.truth_params(unit.truth, mount)
    b = batch.fit(unit.data, groups, NOISE)
    idx = b.estimated
    out = {"z_batch": (b.params - truth)[idx] / b.sigmas()[idx], "sigma": b.sigmas()[idx],
           "cond": b.condition}
    if with_filter:
        f = fullmodel_filter.fit(unit.data, groups, NOISE)
        out["z_filter"] = (f.params - truth)[idx] / f.sigmas()[idx]
        out["agree"] = (np.abs(b.params - f.params)[idx]
                        / np.hypot(b.sigmas()[idx], f.sigmas()[idx]))
    if with_crb:
        psd, cfg = true_noise(unit.truth)
        out["crb"] = np.sqrt(np.diag(batch.cramer_rao(truth, unit.data, groups, psd, cfg)))
    if any(s.label == "up_mz" for s in unit.data.segments):
        out["single_err"] = single_position(unit)[:2] - truth[fm.group_slice("accel_bias")][:2]
        out["full_err"] = (b.params - truth)[fm.group_slice("accel_bias")][:2]
        out["full_sig"] = b.sigmas()[fm.group_slice("accel_bias")][:2]
    return idx, out


def verdict(ok):
    return "PASS" if ok else "FAIL"


def report(name, idx, rows, duration_s):
    z = np.array([r["z_batch"] for r in rows])
    zf = np.array([r["z_filter"] for r in rows if "z_filter" in r])
    ratio = np.mean([r["sigma"] / r["crb"] for r in rows if "crb" in r], axis=0)
    agree = np.array([r["agree"] for r in rows if "agree" in r])
    sig = np.mean([r["sigma"] for r in rows], axis=0)
    names = [fm.NAMES[i] for i in idx]
    print(f"\n=== {name}: {len(rows)} units (filter on {len(zf)}, Cramer-Rao bound on "
          f"{sum('crb' in r for r in rows)}), {duration_s / 60:.1f} min of table time, "
          f"{len(idx)} parameters, design condition {np.mean([r['cond'] for r in rows]):.1f}")
    print(f"{'parameter':<22}{'z mean':>8}{'z std':>7}{'zf std':>7}{'sigma':>12}{'CRB':>12}  "
          f"{'unit':<17}{'sig/CRB':>8}{'agree<1':>8}")
    from labkit.calib.fullmodel_result import USER_UNITS
    for j, n in enumerate(names):
        k, unit, _ = USER_UNITS[n.split(".")[0]]
        crb = np.mean([r["crb"][j] for r in rows if "crb" in r])
        print(f"{n:<22}{z[:, j].mean():>+8.2f}{z[:, j].std():>7.2f}{zf[:, j].std():>7.2f}"
              f"{sig[j] * k:>12.4g}{crb * k:>12.4g}  {unit:<17}{ratio[j]:>8.3f}"
              f"{np.mean(agree[:, j] < 1):>8.0%}")
    res = {"units": len(rows), "filter_units": len(zf), "parameters": len(idx),
           "z_std_range": [float(z.std(0).min()), float(z.std(0).max())],
           "z_mean_max_abs": float(np.abs(z.mean(0)).max()),
           "sigma_over_crb_max": float(ratio.max()),
           "agree_fraction": float(np.mean(agree < 1))}
    zs_ok = 0.8 <= res["z_std_range"][0] and res["z_std_range"][1] <= 1.25
    print(f"z-score std in [0.8, 1.25] for every parameter: {verdict(zs_ok)} "
          f"({res['z_std_range'][0]:.3f} .. {res['z_std_range'][1]:.3f})")
    print(f"|z mean| < 0.3 for every parameter: {verdict(res['z_mean_max_abs'] < 0.3)} "
          f"(max {res['z_mean_max_abs']:.2f})")
    print(f"batch sigma <= 1.2 x Cramer-Rao bound: {verdict(res['sigma_over_crb_max'] <= 1.2)} "
          f"(max ratio {res['sigma_over_crb_max']:.3f})")
    print(f"batch and filter within 1 combined sigma for >= 95 % of parameters: "
          f"{verdict(res['agree_fraction'] >= 0.95)} ({res['agree_fraction']:.1%}; largest "
          f"difference {agree.max():.2f} combined sigma)")
    goals = {"gyro_scale": (200.0, 1e6, "ppm"), "gyro_misalign": (0.2, 1e3, "mrad"),
             "accel_scale": (300.0, 1e6, "ppm")}
    for g, (lim, k, unit) in goals.items():
        cols = [j for j, n in enumerate(names) if n.startswith(g + ".")]
        if cols:
            worst = sig[cols].max() * k
            res[f"{g}_sigma_max"] = worst
            print(f"{g} sigma <= {lim:g} {unit}: {verdict(worst <= lim)} (worst axis {worst:.3g})")
    if "single_err" in rows[0]:
        se = np.array([r["single_err"] for r in rows])
        fe = np.array([r["full_err"] for r in rows])
        fs = np.mean([r["full_sig"] for r in rows], axis=0)
        rms_s, rms_f = np.sqrt((se ** 2).mean(0)), np.sqrt((fe ** 2).mean(0))
        res["horizontal_bias_rms_single_mps2"] = rms_s.tolist()
        res["horizontal_bias_rms_full_mps2"] = rms_f.tolist()
        print(f"horizontal accel bias error RMS (x, y), m/s^2: single level position "
              f"{rms_s[0]:.2e}, {rms_s[1]:.2e} (tilt-limited: g * 0.3 deg = "
              f"{9.79 * math.radians(0.3):.1e});  full model {rms_f[0]:.2e}, {rms_f[1]:.2e} "
              f"(its sigma {fs[0]:.1e}, {fs[1]:.1e}): "
              f"{verdict(bool(np.all(rms_f < 0.2 * rms_s)))}")
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=300, help="units per procedure (batch z-scores)")
    ap.add_argument("--filter-units", type=int, default=50, help="of which also run the filter")
    ap.add_argument("--crb-units", type=int, default=20,
                    help="of which also compute the Cramer-Rao bound")
    ap.add_argument("--procedures", default="full_cal,six_position,multi_position,rate_transfer")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    station = default_station()
    summary = {}
    for name in a.procedures.split(","):
        plan = compile_plan(str(ROOT / "procedures" / f"{name}.yaml"), station)
        pieces = plan_pieces(plan)
        rng = np.random.default_rng([a.seed, len(name)])
        rows, idx = [], None
        for u in range(a.units):
            idx, row = run_unit(name, plan, pieces, rng, seed=[a.seed, u, len(name)],
                                with_filter=u < a.filter_units, with_crb=u < a.crb_units)
            rows.append(row)
        summary[name] = report(name, idx, rows, plan.total_duration_s)
        sys.stdout.flush()
    print(json.dumps(summary, default=float))


if __name__ == "__main__":
    main()
