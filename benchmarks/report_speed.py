"""Report speed: `labkit report` of the fixture sessions once they are calibrated.

Copies fixtures/sessions/ to a temporary folder (the fixtures stay untouched), builds one report
so that every session has its stored calibration and free-integration cases, then times further
builds into fresh folders. Prints each time, the best, the target and a JSON summary last.

    python benchmarks/report_speed.py [--repeats 3] [--workers N] [--smoke]

--smoke: one fixture session, one timed build: the script runs, its times mean nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time

from labkit.report.build import ReportOptions, build_report

ROOT = pathlib.Path(__file__).resolve().parents[1]
TARGET_S = 10.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--workers", type=int, default=None, help="plot processes (default: per CPU)")
    p.add_argument("--smoke", action="store_true", help="one session, one build")
    a = p.parse_args(argv)
    files = sorted((ROOT / "fixtures" / "sessions").glob("*.h5"))
    if a.smoke:
        files, a.repeats = [f for f in files if f.name == "m3_static_20hz.h5"], 1
    if not files:
        sys.exit("no fixture sessions: python fixtures/make_fixtures.py")
    opts = ReportOptions(progress=False)
    if a.workers is not None:
        opts.workers = a.workers
    with tempfile.TemporaryDirectory(prefix="labkit-report-speed-") as tmp:
        tmp = pathlib.Path(tmp)
        paths = []
        for f in files:
            shutil.copy(f, tmp / f.name)
            paths.append(str(tmp / f.name))
        t0 = time.perf_counter()
        build_report(paths, tmp / "warm", options=opts)      # calibrates what lacks a result
        warm_s = time.perf_counter() - t0
        times = []
        for k in range(a.repeats):
            t0 = time.perf_counter()
            build_report(paths, tmp / f"r{k}", options=opts)
            times.append(time.perf_counter() - t0)
            print(f"report of {len(paths)} calibrated sessions: {times[-1]:.2f} s")
    best = min(times)
    print(f"first build (calibrating as needed) {warm_s:.2f} s; best {best:.2f} s "
          f"with {opts.workers} plot process(es) on {os.cpu_count()} CPUs; target < {TARGET_S:g} s: "
          f"{'met' if best < TARGET_S else 'NOT met'}")
    print(json.dumps({"sessions": len(paths), "first_s": warm_s, "times_s": times, "best_s": best,
                      "workers": opts.workers, "cpus": os.cpu_count(), "target_s": TARGET_S}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
