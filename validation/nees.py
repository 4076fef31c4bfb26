"""Filter consistency over simulated mountings: NEES of the six bias states and RMS error
against the Cramer-Rao floor of a constant bias in white noise.

Each mounting draws new turn-on biases from the filter's prior (data-sheet bounds as 2-sigma:
accelerometer 0.06 m/s^2, gyro 0.5 deg/s), a new table heading and new sensor noise, simulates
a record (labkit.testing.synth, data-sheet ARW/VRW) and calibrates it.

The mounting is perfect here (validation/mounting.py adds an unknown one), so the filter's own
covariance is what is tested: the noise sigma, without the mounting term.

NEES = e^T P^-1 e over the 6 bias states (e = estimate - truth, P = final bias covariance).
If the filter is consistent each run is chi-square with 6 degrees of freedom and the mean over
N runs lies in [chi2(0.025, 6N)/N, chi2(0.975, 6N)/N] with 95 % probability.

Floor: a constant bias seen through white noise of density ARW (VRW) for T seconds cannot be
known better than ARW/sqrt(T) (VRW/sqrt(T)); with the prior, 1/sqrt(1/sigma0^2 + T/ARW^2).

Observability (static, level, table attitude measured): all six biases are observable. The
gyro drifts show directly in the measured attitude, the accelerometer biases in the measured
velocity; the horizontal ones are told apart from a tilt only by the attitude reference. The
observability check at the end runs a static record with the attitude measurement switched off
(R huge): then b_ax and b_ay stay near 2e-2 m/s^2 however long the record (a tilt of about
0.1 deg explains them), b_gz is seen only faintly (Earth-rate coupling of a heading error),
while b_az and the horizontal gyro drifts still converge as 1/sqrt(T).

    python validation/nees.py [--mountings 200] [--seconds 120] [--rate 20] [--json out.json]
                              [--workers N | --scheduler tcp://HOST:PORT]

Every mounting's draws come from the campaign's generator in order before any runs, so the
numbers are the same whether the mountings run here or on a dask cluster (labkit.core.fleet).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import numpy as np
from scipy import stats

from labkit.core import fleet
from labkit.calib.filter import FilterConfig, calibrate
from labkit.testing.synth import make_session, random_biases

ARW_DPS_RTHZ = 4.5 / 60.0
VRW_MPS_RTHZ = 1.0 / 60.0
SIGMA0_ACCEL = 0.06
SIGMA0_GYRO_DPS = 0.5

fleet.send_by_value(__name__)        # the workers cannot import this script


def nees_band(n_runs: int, dof: int = 6, p: float = 0.95):
    """95 % band of the run-averaged NEES for n_runs consistent runs."""
    a = (1 - p) / 2
    return (stats.chi2.ppf(a, dof * n_runs) / n_runs, stats.chi2.ppf(1 - a, dof * n_runs) / n_runs)


def one_mounting(m: dict) -> dict:
    """Simulate and calibrate one mounting (its turn-on biases, table heading, noise seed and
    record): NEES, errors, sigmas and convergence time. Plain dicts travel to any worker."""
    cfg = FilterConfig(arw_dps_rthz=m["arw"], vrw_mps_rthz=m["vrw"],
                       accel_bias_sigma0_mps2=SIGMA0_ACCEL, gyro_drift_sigma0_dps=SIGMA0_GYRO_DPS)
    ba, bg = np.asarray(m["accel_bias_mps2"]), np.asarray(m["gyro_drift_dps"])
    data, _ = make_session(m["duration_s"], m["rate_hz"], ba, bg, m["arw"], m["vrw"],
                           yaw_rate_dps=m["yaw_rate_dps"], attitude_deg=(0.0, 0.0, m["yaw0_deg"]),
                           seed=m["seed"])
    r = calibrate(data, cfg)
    e = np.r_[r.accel_bias_mps2 - ba, np.deg2rad(r.gyro_drift_dps - bg)]
    P = r.final_covariance[9:15, 9:15]
    return {"nees": float(e @ np.linalg.solve(P, e)),
            "err": np.r_[r.accel_bias_mps2 - ba, r.gyro_drift_dps - bg],
            "sig": np.r_[r.accel_bias_noise_sigma_mps2, r.gyro_drift_noise_sigma_dps],
            "conv": r.convergence_time_s if r.convergence_time_s is not None else math.nan}


def run_campaign(n_mountings=200, duration_s=120.0, rate_hz=20.0, yaw_rate_dps=0.0, seed=2024,
                 arw=ARW_DPS_RTHZ, vrw=VRW_MPS_RTHZ, fleet_options=None, dask_client=None):
    """Calibrate n_mountings simulated records; returns a dict of per-run and summary numbers."""
    rng = np.random.default_rng(seed)
    mountings = []
    for _ in range(n_mountings):
        ba, bg = random_biases(rng, SIGMA0_ACCEL, SIGMA0_GYRO_DPS)
        yaw0 = float(rng.uniform(-180.0, 180.0))
        mountings.append({"accel_bias_mps2": ba.tolist(), "gyro_drift_dps": bg.tolist(),
                          "yaw0_deg": yaw0, "seed": int(rng.integers(2**31)),
                          "duration_s": duration_s, "rate_hz": rate_hz,
                          "yaw_rate_dps": yaw_rate_dps, "arw": arw, "vrw": vrw})
    outcomes = fleet.run(one_mounting, mountings, fleet_options, dask_client=dask_client,
                         name="nees")
    failed = [o.error for o in outcomes if not o.ok]
    if failed:
        raise RuntimeError(f"{len(failed)} mounting(s) failed: {failed[0]}")
    runs = [o.value for o in outcomes]
    nees = [r["nees"] for r in runs]
    err, sig, conv = [r["err"] for r in runs], [r["sig"] for r in runs], [r["conv"] for r in runs]
    nees, err, sig = np.array(nees), np.array(err), np.array(sig)
    T = duration_s
    floor = np.r_[[vrw / math.sqrt(T)] * 3, [arw / math.sqrt(T)] * 3]
    floor_bayes = np.r_[[1 / math.sqrt(1 / SIGMA0_ACCEL**2 + T / vrw**2)] * 3,
                        [1 / math.sqrt(1 / SIGMA0_GYRO_DPS**2 + T / arw**2)] * 3]
    rms = np.sqrt(np.mean(err**2, axis=0))
    lo1, hi1 = stats.chi2.ppf([0.025, 0.975], 6)
    lo, hi = nees_band(n_mountings)
    return {
        "n_mountings": n_mountings, "duration_s": T, "rate_hz": rate_hz,
        "yaw_rate_dps": yaw_rate_dps, "seed": seed,
        "nees_per_run": nees.tolist(), "nees_mean": float(nees.mean()),
        "nees_band_mean": [float(lo), float(hi)],
        "nees_band_run": [float(lo1), float(hi1)],
        "runs_inside_band": float(np.mean((nees >= lo1) & (nees <= hi1))),
        "rms_error": rms.tolist(), "mean_sigma": sig.mean(axis=0).tolist(),
        "floor": floor.tolist(), "floor_with_prior": floor_bayes.tolist(),
        "rms_over_floor": (rms / floor).tolist(),
        "rms_over_floor_pooled": [float(np.sqrt(np.mean(err[:, :3] ** 2)) / floor[0]),
                                  float(np.sqrt(np.mean(err[:, 3:] ** 2)) / floor[3])],
        "rms_over_floor_mc_sigma": 1.0 / math.sqrt(2 * n_mountings),
        "sigma_over_floor": (sig.mean(axis=0) / floor).tolist(),
        "convergence_time_s_median": float(np.nanmedian(conv)),
    }


def observability_check(durations=(60.0, 240.0), seed=5):
    """Final 1-sigma of the six biases with and without the attitude measurement (static)."""
    out = {}
    rng = np.random.default_rng(seed)
    ba, bg = random_biases(rng, SIGMA0_ACCEL, SIGMA0_GYRO_DPS)
    for T in durations:
        data, _ = make_session(T, 20.0, ba, bg, ARW_DPS_RTHZ, VRW_MPS_RTHZ, seed=seed)
        row = {}
        for label, r_att in (("attitude measured", None), ("no attitude", 1e6)):
            cfg = FilterConfig(accel_bias_sigma0_mps2=SIGMA0_ACCEL,
                               gyro_drift_sigma0_dps=SIGMA0_GYRO_DPS)
            if r_att is not None:
                r = list(cfg.r_diag)
                r[6:9] = [r_att] * 3
                cfg = dataclasses.replace(cfg, r_diag=tuple(r))
            res = calibrate(data, cfg)
            row[label] = {"accel_sigma_mps2": res.accel_bias_noise_sigma_mps2.tolist(),
                          "gyro_sigma_dps": res.gyro_drift_noise_sigma_dps.tolist()}
        out[f"{T:g} s"] = row
    return out


def _report(c):
    names = ("b_ax", "b_ay", "b_az", "b_gx", "b_gy", "b_gz")
    lo, hi = c["nees_band_mean"]
    ok_nees = lo <= c["nees_mean"] <= hi
    print(f"\n== {c['n_mountings']} mountings, {c['duration_s']:g} s at {c['rate_hz']:g} Hz,"
          f" yaw rate {c['yaw_rate_dps']:g} deg/s ==")
    print(f"NEES (6 bias states): mean {c['nees_mean']:.3f}, 95 % band [{lo:.3f}, {hi:.3f}]"
          f" -> {'inside' if ok_nees else 'OUTSIDE'}; runs inside their own band"
          f" [{c['nees_band_run'][0]:.2f}, {c['nees_band_run'][1]:.2f}]:"
          f" {100 * c['runs_inside_band']:.1f} % (expect 95 %)")
    per = np.array(c["nees_per_run"])
    print(f"   per run: min {per.min():.2f}, median {np.median(per):.2f}, max {per.max():.2f}")
    print(f"{'state':<6}{'RMS err':>12}{'floor':>12}{'RMS/floor':>11}{'sigma/floor':>13}")
    for i, n in enumerate(names):
        print(f"{n:<6}{c['rms_error'][i]:>12.3e}{c['floor'][i]:>12.3e}"
              f"{c['rms_over_floor'][i]:>11.3f}{c['sigma_over_floor'][i]:>13.3f}")
    pa, pg = c["rms_over_floor_pooled"]
    print(f"pooled RMS/floor: accel {pa:.3f}, gyro {pg:.3f} (Monte-Carlo 1-sigma of a"
          f" component ratio: {c['rms_over_floor_mc_sigma']:.3f}); units m/s^2 and deg/s")
    print(f"median convergence time {c['convergence_time_s_median']:.1f} s")
    return ok_nees and max(pa, pg) <= 1.2


def _campaigns(args, dask_client):
    return [run_campaign(args.mountings, args.seconds, args.rate, dask_client=dask_client),
            run_campaign(max(50, args.mountings // 4), args.seconds, 133.0, seed=7,
                         dask_client=dask_client),
            run_campaign(max(50, args.mountings // 4), args.seconds, 20.0, yaw_rate_dps=6.0,
                         seed=11, dask_client=dask_client)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mountings", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--json", help="write all numbers to this file")
    fleet.add_arguments(ap)
    args = ap.parse_args(argv)
    opts = fleet.options_from_args(args)
    if opts.distributed:
        with fleet.client(opts) as c:
            runs = _campaigns(args, c)
    else:
        runs = _campaigns(args, None)
    ok = all([_report(c) for c in runs])
    obs = observability_check()
    print("\n== observability, static: final 1-sigma (accel m/s^2 | gyro deg/s) ==")
    for T, row in obs.items():
        for label, v in row.items():
            a = " ".join(f"{s:.2e}" for s in v["accel_sigma_mps2"])
            g = " ".join(f"{s:.2e}" for s in v["gyro_sigma_dps"])
            print(f"{T:>6} {label:<18} {a} | {g}")
    summary = {"goals_met": bool(ok), "campaigns": [
        {k: v for k, v in c.items() if k != "nees_per_run"} for c in runs],
        "observability": obs}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"campaigns": runs, "observability": obs}, fh, indent=1)
    print(json.dumps({"goals_met": summary["goals_met"],
                      "nees_mean": [round(c["nees_mean"], 3) for c in runs],
                      "nees_band": [[round(v, 3) for v in c["nees_band_mean"]] for c in runs],
                      "rms_over_floor_pooled": [[round(v, 3) for v in c["rms_over_floor_pooled"]]
                                                for c in runs]}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
