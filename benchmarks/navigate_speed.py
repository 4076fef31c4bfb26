"""Field navigator speed on the thesis's drive length: 3050 s at 20 Hz (61,000 IMU samples, 6,100
GPS epochs at 2 Hz), against a peer in the same run: the calibration's compiled 15-state
sigma-point loop (labkit.nav.kernels.run_filter) over the same samples with no update, i.e. the
bare prediction cost the navigator builds on.

Prints CPU seconds of this thread for both (best of --repeats), their ratio, samples per second
and the ratio to real time; a JSON summary is the last line. Goal: the navigator's filter under
1 s of one core for the whole drive.

    python benchmarks/navigate_speed.py [--repeats 3] [--smoke]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from labkit.nav import kernels
from labkit.nav import loose_kernels as lk
from labkit.nav.alignment import initial_state
from labkit.flows.field_data import field_data_from_scenario
from labkit.nav.loose import NavOptions, gps_arrays, run_filter


def _best(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - c0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--smoke", action="store_true",
                    help="the short drive, once: the script runs, the times mean nothing")
    a = ap.parse_args(argv)
    if a.smoke:
        a.repeats = 1
    data = field_data_from_scenario("short" if a.smoke else "thesis-route", seed=1)
    opts = NavOptions()
    q, _ = opts.noise_psd(data)
    init = initial_state(data, opts, q)
    init.index = 0                             # the whole record, parked part included
    t = np.ascontiguousarray(data.imu.t_s)
    gyro = np.ascontiguousarray(np.radians(data.imu.rate_dps))
    accel = np.ascontiguousarray(data.imu.accel_mps2)
    gin = gps_arrays(data, opts)
    fix = gin.fix
    tg = np.ascontiguousarray(data.gps.t_s)

    def nav():
        out = run_filter(data, opts, init, gin, q)
        assert out[0] == lk.OK

    no_update = np.zeros(t.size, np.bool_)
    z9 = np.zeros((t.size, 9))
    circ = np.zeros(15, np.bool_)
    circ[6:9] = True

    def peer():
        kernels.run_filter(t, gyro, accel, z9, no_update, init.x, init.P[:15, :15],
                           np.ones(9), 15, 0.0, q[0], q[1], q[2], q[3], circ, 2)

    c0 = time.perf_counter()
    nav()
    peer()
    first = time.perf_counter() - c0
    t_nav, t_peer = _best(nav, a.repeats), _best(peer, a.repeats)
    duration = float(t[-1] - t[0])
    print(f"drive: {duration:.0f} s, {t.size} IMU samples, {tg.size} GPS epochs "
          f"({int(fix.sum())} fixes); first calls incl. compile/cache load {first:.2f} s")
    print(f"navigator : {t_nav:.3f} s CPU ({t.size / t_nav:,.0f} samples/s, "
          f"{duration / t_nav:,.0f} x real time)")
    print(f"peer      : {t_peer:.3f} s CPU (15-state prediction only)")
    print(f"ratio     : {t_nav / t_peer:.2f} x the bare prediction")
    print(f"goal      : {'PASS' if t_nav < 1.0 else 'FAIL'} (under 1 s)")
    summary = {"imu_samples": int(t.size), "gps_epochs": int(tg.size), "navigator_cpu_s":
               round(t_nav, 4), "peer_cpu_s": round(t_peer, 4),
               "ratio_to_peer": round(t_nav / t_peer, 3),
               "samples_per_s": round(t.size / t_nav), "realtime_factor": round(duration / t_nav, 1),
               "under_1s": t_nav < 1.0}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
