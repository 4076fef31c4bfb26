"""The mounting term over simulated mountings: z-scores of every bias and NEES of the six, with
the IMU case turned on the table by an angle the reference does not know.

Each mounting draws turn-on biases from the filter's prior (data-sheet bounds as 2-sigma:
0.06 m/s^2, 0.5 deg/s), a table heading, a tilt about the IMU's x and y axes from N(0, tilt
sigma) and a heading error about z from N(0, heading sigma); the sensors see the rotated inputs
(labkit.testing.synth with mount_rad, World's mounting misalignment) while the calibration is told
the table's attitude only, as on the bench. White noise at the data sheet (ARW 4.5 deg/sqrt(h),
VRW 1 m/s/sqrt(h)).

Each campaign runs twice on the same records: with the stated sigmas (the record sigma carries
g x tilt and rate x tilt) and with both set to 0 (the filter's own sigma, as before the mounting
term). Pass: every z std within 0.8-1.25 and the mean NEES inside its 95 % band with the stated
sigmas; the zero-sigma run shows the overconfidence on the horizontal accelerometers (and, on a
turning table, the horizontal gyros).

z = (estimate - truth) / record sigma, per bias. NEES = e^T P^-1 e over the six, P the record
covariance (the filter's plus J S J^T). For N consistent runs the mean NEES lies in
[chi2(0.025, 6N) / N, chi2(0.975, 6N) / N] with 95 % probability; the sample std of N unit
normals has a standard error of 1 / sqrt(2 N) (0.05 at 200).

    python validation/mounting.py [--mountings 200] [--seconds 120] [--rate 20]
        [--tilt-sigma 0.05] [--heading-sigma 0.2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
from scipy import stats

from labkit.calib.filter import FilterConfig, calibrate
from labkit.testing.synth import make_session, random_biases

ARW_DPS_RTHZ = 4.5 / 60.0
VRW_MPS_RTHZ = 1.0 / 60.0
SIGMA0_ACCEL = 0.06
SIGMA0_GYRO_DPS = 0.5
NAMES = ("b_ax", "b_ay", "b_az", "b_gx", "b_gy", "b_gz")
Z_STD_BAND = (0.8, 1.25)


def nees_band(n_runs: int, dof: int = 6, p: float = 0.95):
    a = (1 - p) / 2
    return (stats.chi2.ppf(a, dof * n_runs) / n_runs, stats.chi2.ppf(1 - a, dof * n_runs) / n_runs)


def _scores(res, ba, bg):
    """(z (6,), NEES) of one result against the truth, in SI for the covariance."""
    e = np.r_[res.accel_bias_mps2 - ba, np.deg2rad(res.gyro_drift_dps - bg)]
    sd = np.sqrt(np.diag(res.bias_covariance))
    return e / sd, float(e @ np.linalg.solve(res.bias_covariance, e))


def run_campaign(n_mountings=200, duration_s=120.0, rate_hz=20.0, yaw_rate_dps=0.0,
                 tilt_sigma_deg=0.05, heading_sigma_deg=0.2, seed=12):
    rng = np.random.default_rng(seed)
    stated = FilterConfig(accel_bias_sigma0_mps2=SIGMA0_ACCEL, gyro_drift_sigma0_dps=SIGMA0_GYRO_DPS,
                          tilt_sigma_deg=tilt_sigma_deg, heading_sigma_deg=heading_sigma_deg)
    blind = FilterConfig(accel_bias_sigma0_mps2=SIGMA0_ACCEL, gyro_drift_sigma0_dps=SIGMA0_GYRO_DPS,
                         tilt_sigma_deg=0.0, heading_sigma_deg=0.0)
    out = {"stated": {"z": [], "nees": []}, "blind": {"z": [], "nees": []},
           "mounting_sigma": [], "noise_sigma": []}
    for _ in range(n_mountings):
        ba, bg = random_biases(rng, SIGMA0_ACCEL, SIGMA0_GYRO_DPS)
        yaw0 = float(rng.uniform(-180.0, 180.0))
        mount = np.deg2rad(np.r_[tilt_sigma_deg * rng.standard_normal(2),
                                 heading_sigma_deg * rng.standard_normal()])
        data, _ = make_session(duration_s, rate_hz, ba, bg, ARW_DPS_RTHZ, VRW_MPS_RTHZ,
                               yaw_rate_dps=yaw_rate_dps, attitude_deg=(0.0, 0.0, yaw0),
                               seed=int(rng.integers(2**31)), mount_rad=mount)
        for key, cfg in (("stated", stated), ("blind", blind)):
            res = calibrate(data, cfg)
            z, nees = _scores(res, ba, bg)
            out[key]["z"].append(z.tolist())
            out[key]["nees"].append(nees)
            if key == "stated":
                out["mounting_sigma"].append(np.r_[res.accel_bias_mounting_sigma_mps2,
                                                   res.gyro_drift_mounting_sigma_dps].tolist())
                out["noise_sigma"].append(np.r_[res.accel_bias_noise_sigma_mps2,
                                                res.gyro_drift_noise_sigma_dps].tolist())
    lo, hi = nees_band(n_mountings)
    summary = {"n_mountings": n_mountings, "duration_s": duration_s, "rate_hz": rate_hz,
               "yaw_rate_dps": yaw_rate_dps, "tilt_sigma_deg": tilt_sigma_deg,
               "heading_sigma_deg": heading_sigma_deg, "seed": seed,
               "nees_band_mean": [float(lo), float(hi)],
               "z_std_standard_error": 1.0 / math.sqrt(2 * n_mountings),
               "mean_mounting_sigma": np.mean(out["mounting_sigma"], axis=0).tolist(),
               "mean_noise_sigma": np.mean(out["noise_sigma"], axis=0).tolist()}
    for key in ("stated", "blind"):
        z = np.array(out[key]["z"])
        nees = np.array(out[key]["nees"])
        summary[key] = {"z_mean": z.mean(axis=0).tolist(), "z_std": z.std(axis=0, ddof=1).tolist(),
                        "nees_mean": float(nees.mean()),
                        "nees_inside": bool(lo <= nees.mean() <= hi),
                        "z_std_inside": [bool(Z_STD_BAND[0] <= v <= Z_STD_BAND[1])
                                         for v in z.std(axis=0, ddof=1)]}
    return summary


def _report(c) -> bool:
    lo, hi = c["nees_band_mean"]
    print(f"\n== {c['n_mountings']} mountings, {c['duration_s']:g} s at {c['rate_hz']:g} Hz, "
          f"yaw rate {c['yaw_rate_dps']:g} deg/s; unknown tilt N(0, {c['tilt_sigma_deg']:g} deg), "
          f"heading N(0, {c['heading_sigma_deg']:g} deg) ==")
    print(f"z std band {Z_STD_BAND[0]}-{Z_STD_BAND[1]} (standard error of a z std "
          f"{c['z_std_standard_error']:.3f}); mean NEES 95 % band [{lo:.3f}, {hi:.3f}]")
    print(f"{'state':<6}{'noise sigma':>13}{'mounting':>11}"
          f"{'z mean':>9}{'z std':>8}{'':>3}{'z mean':>9}{'z std':>8}")
    print(f"{'':<30}{'-- stated sigmas --':>22}{'-- sigmas 0 --':>20}")
    for i, n in enumerate(NAMES):
        s, b = c["stated"], c["blind"]
        print(f"{n:<6}{c['mean_noise_sigma'][i]:>13.3e}{c['mean_mounting_sigma'][i]:>11.2e}"
              f"{s['z_mean'][i]:>9.3f}{s['z_std'][i]:>8.3f}{'' if s['z_std_inside'][i] else ' !':>3}"
              f"{b['z_mean'][i]:>9.3f}{b['z_std'][i]:>8.3f}{'' if b['z_std_inside'][i] else ' !':>3}")
    for key, label in (("stated", "stated sigmas"), ("blind", "sigmas 0")):
        v = c[key]
        print(f"mean NEES, {label}: {v['nees_mean']:.3f} -> "
              f"{'inside' if v['nees_inside'] else 'OUTSIDE'} [{lo:.3f}, {hi:.3f}]")
    print("(units: m/s^2 and deg/s; ! = z std outside the band)")
    ok = c["stated"]["nees_inside"] and all(c["stated"]["z_std_inside"])
    shows = not c["blind"]["nees_inside"] and not all(c["blind"]["z_std_inside"][:2])
    return ok and shows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mountings", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--tilt-sigma", type=float, default=0.05)
    ap.add_argument("--heading-sigma", type=float, default=0.2)
    ap.add_argument("--json", help="write all numbers to this file")
    a = ap.parse_args(argv)
    if a.mountings < 40:
        ap.error("--mountings: at least 40 for a z std to mean anything")
    kw = dict(duration_s=a.seconds, rate_hz=a.rate, tilt_sigma_deg=a.tilt_sigma,
              heading_sigma_deg=a.heading_sigma)
    runs = [run_campaign(a.mountings, **kw),
            run_campaign(max(40, a.mountings // 2), yaw_rate_dps=6.0, seed=13, **kw)]
    ok = all([_report(c) for c in runs])
    print(f"\n{'PASS' if ok else 'FAIL'}: stated sigmas consistent, zero sigmas overconfident")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    print(json.dumps({"pass": ok, "campaigns": [
        {k: c[k] for k in ("n_mountings", "yaw_rate_dps", "tilt_sigma_deg")}
        | {"stated_nees": c["stated"]["nees_mean"], "blind_nees": c["blind"]["nees_mean"],
           "stated_z_std": c["stated"]["z_std"], "blind_z_std": c["blind"]["z_std"]}
        for c in runs]}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
