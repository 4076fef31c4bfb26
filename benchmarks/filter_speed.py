"""Filter speed: labkit's compiled sigma-point filter against filterpy's UnscentedKalmanFilter.

Both run the same model on the same synthetic 133 Hz static record in this process: filterpy with
labkit's numpy mechanization as fx (strapdown.rk4_step), Julier sigma points with the same kappa,
the same Q per step, R, P0, and the same linear measurement. Prints microseconds per sample for
both, their ratio, labkit's real-time factor at 133 Hz, and a JSON summary as the last line.

    python benchmarks/filter_speed.py [--seconds 120] [--filterpy-samples 400] [--repeats 5]
    python benchmarks/filter_speed.py --smoke        # tiny sizes: it runs, the times mean nothing

filterpy is a test/benchmark dependency only; labkit never imports it.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from labkit.testing import synth
from labkit.core.angles import wrap_rad
from labkit.nav import kernels, spkf
from labkit.calib.filter import _KERNEL_ARGS, FilterConfig, filter_problem
from labkit.calib.models import process_noise
from labkit.nav import strapdown


def make_filterpy_ukf(pb: dict):
    """A filterpy UKF set up with the model, noise and sigma points of a labkit filter problem."""
    from filterpy.kalman import JulierSigmaPoints, UnscentedKalmanFilter

    n = pb["n"]
    circ, circ_z = pb["circ"][:n], pb["circ"][:9]
    fixed = pb["x0"][n:]

    def fx(x, dt, g0, a0, g1, a1):
        full = np.concatenate([x, fixed])
        return strapdown.rk4_step(full, g0, a0, g1, a1, dt)[:n]

    ukf = UnscentedKalmanFilter(
        dim_x=n, dim_z=9, dt=0.0, hx=lambda x: x[:9], fx=fx,
        points=JulierSigmaPoints(n, kappa=pb["kappa"]),
        x_mean_fn=lambda s, w: spkf.wrapped_mean(s, w, circ),
        z_mean_fn=lambda s, w: spkf.wrapped_mean(s, w, circ_z),
        residual_x=lambda a, b: spkf.residual(a, b, circ),
        residual_z=lambda a, b: spkf.residual(a, b, circ_z),
        state_add=lambda x, d: np.where(circ, wrap_rad(x + d), x + d))
    ukf.x = pb["x0"][:n].copy()
    ukf.P = pb["P0"].copy()
    ukf.R = np.diag(pb["r_diag"])
    # filterpy updates with the sigma points of its last predict; before the first one, draw
    # them from the initial (x, P) so that an update at the first sample is the linear one.
    ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
    return ukf


def run_filterpy(pb: dict, n_samples: int | None = None):
    """Drive a filterpy UKF over the first n_samples; returns (ukf, states (N, n))."""
    ukf = make_filterpy_ukf(pb)
    n = pb["n"]
    t, gyro, accel = pb["t"], pb["gyro"], pb["accel"]
    N = t.size if n_samples is None else min(n_samples, t.size)
    Q = np.zeros((15, 15))
    xs = np.zeros((N, n))
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            full = np.concatenate([ukf.x, pb["x0"][n:]])
            process_noise(full, dt, n, pb["q_accel"], pb["q_gyro"], pb["q_accel_bias"],
                          pb["q_gyro_bias"], Q)
            ukf.Q = Q[:n, :n].copy()
            ukf.predict(dt=dt, g0=gyro[k - 1], a0=accel[k - 1], g1=gyro[k], a1=accel[k])
        if pb["do_update"][k]:
            ukf.update(pb["z"][k])
        xs[k] = ukf.x
    return ukf, xs


def _best_time(fn, repeats):
    """(best thread CPU time, best wall time) over repeats, seconds.

    CPU time of this thread is the "one core" figure: it does not count time the thread spent
    descheduled when other processes share the machine.
    """
    cpu, wall = float("inf"), float("inf")
    for _ in range(repeats):
        c0, w0 = time.thread_time(), time.perf_counter()
        fn()
        cpu = min(cpu, time.thread_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="record length for labkit")
    ap.add_argument("--filterpy-samples", type=int, default=400,
                    help="samples filterpy runs (it is slow)")
    ap.add_argument("--repeats", type=int, default=5, help="best of this many labkit runs")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes: the script runs, the times mean nothing")
    args = ap.parse_args(argv)
    if args.smoke:
        args.seconds, args.filterpy_samples, args.repeats = 5.0, 10, 1

    rate_hz = 133.0
    data, _ = synth.make_session(args.seconds, rate_hz, accel_bias_mps2=(-0.013, 0.055, -0.011),
                                 gyro_drift_dps=(0.17, 0.14, 0.35), seed=7)
    cfg = FilterConfig(accel_bias_sigma0_mps2=0.06, gyro_drift_sigma0_dps=0.5)
    pb = filter_problem(data, cfg)
    kargs = [pb[k] for k in _KERNEL_ARGS]
    t_compile = time.perf_counter()
    kernels.run_filter(*kargs)                       # compile or load from cache
    t_compile = time.perf_counter() - t_compile
    c_lab, w_lab = _best_time(lambda: kernels.run_filter(*kargs), args.repeats)
    us_lab, us_lab_wall = c_lab / data.t_s.size * 1e6, w_lab / data.t_s.size * 1e6

    n_fp = min(args.filterpy_samples, data.t_s.size)
    c_fp, w_fp = _best_time(lambda: run_filterpy(pb, n_fp), 2)
    us_fp, us_fp_wall = c_fp / n_fp * 1e6, w_fp / n_fp * 1e6

    rt = (1.0 / rate_hz) / (us_lab * 1e-6)
    print(f"record: {data.t_s.size} samples at {rate_hz:g} Hz, 15 states, 31 sigma points, kappa 0"
          " (labkit skips propagating the zero-weight centre point; filterpy propagates it)")
    print(f"labkit   : {us_lab:10.2f} us/sample CPU ({us_lab_wall:.2f} wall; best of"
          f" {args.repeats}; first call incl. compile/cache load {t_compile:.2f} s)")
    print(f"filterpy : {us_fp:10.2f} us/sample CPU ({us_fp_wall:.2f} wall; {n_fp} samples,"
          " best of 2)")
    print(f"speed-up : {us_fp / us_lab:10.0f} x (CPU; {us_fp_wall / us_lab_wall:.0f} x wall)")
    print(f"real time: {rt:10.0f} x at {rate_hz:g} Hz on one core")
    summary = {"labkit_us_per_sample": round(us_lab, 3), "filterpy_us_per_sample": round(us_fp, 1),
               "labkit_us_per_sample_wall": round(us_lab_wall, 3),
               "filterpy_us_per_sample_wall": round(us_fp_wall, 1),
               "speedup": round(us_fp / us_lab, 1), "realtime_factor_133hz": round(rt, 1),
               "labkit_samples": int(data.t_s.size), "filterpy_samples": int(n_fp)}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
