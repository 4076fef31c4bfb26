"""The first run of a fresh install: `labkit run static_133hz.yaml` (the end-of-run calibration
included) with numba's cache empty, then the same run again with the cache it left.

Both runs start the simulators, record 630 s of virtual time and calibrate the record. The first
pays for compiling the calibration's kernels (in the kernel worker, while the run records: see
labkit.core.kernel_worker); the second loads them. Prints both wall times, their ratio (the peer
of the cold run is the warm one), the machine's load average around them and a JSON summary as
the last line. Rounds alternate cold and warm, each cold round with a new empty cache; the
fastest of each is kept, as the machine may be shared.

    python benchmarks/first_run.py [--rounds 1] [PROCEDURE]
    python benchmarks/first_run.py --smoke     # a 5 s record, no calibration: it runs
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# --smoke: the shortest procedure with a record (as run_speed.py's)
SMOKE = ("name: smoke\nsteps:\n  - servo: on\n"
         "  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}\n"
         "  - imu: {mode: continuous}\n  - record: {duration_s: 5, label: static}\n"
         "  - servo: off\n")


def timed_run(procedure: str, cache: Path, extra: list) -> float:
    """Wall time of one `labkit run` of this checkout with numba's cache at `cache`."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache),
           "PYTHONPATH": os.pathsep.join([str(ROOT)] + [p for p in
                                          os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "labkit", "run", procedure, "--out", out, "--quiet", *extra]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out)
        wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"labkit run failed ({r.returncode}):\n{r.stdout[-600:]}{r.stderr[-600:]}")
    if "calibration failed" in r.stdout + r.stderr:
        raise SystemExit(f"the run's calibration failed:\n{r.stdout[-600:]}")
    return wall


def measure(procedure: str, rounds: int, extra: list) -> dict:
    load0 = os.getloadavg()
    cold, warm = [], []
    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as cache:     # empty: the fresh install
            cold.append(timed_run(procedure, Path(cache), extra))
            warm.append(timed_run(procedure, Path(cache), extra))
    load1 = os.getloadavg()
    return {"procedure": procedure, "rounds": rounds, "cold_s": round(min(cold), 2),
            "warm_s": round(min(warm), 2), "cold_over_warm": round(min(cold) / min(warm), 2),
            "cold_all_s": [round(c, 2) for c in cold], "warm_all_s": [round(w, 2) for w in warm],
            "cores": os.cpu_count(), "machine": platform.processor() or platform.machine(),
            "load_avg_before": [round(v, 2) for v in load0],
            "load_avg_after": [round(v, 2) for v in load1]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("procedure", nargs="?", default="static_133hz.yaml")
    ap.add_argument("--rounds", type=int, default=1, help="cold+warm pairs; the fastest is kept")
    ap.add_argument("--smoke", action="store_true", help="a 5 s record without calibration")
    args = ap.parse_args(argv)
    if args.smoke:
        with tempfile.TemporaryDirectory() as tmp:
            proc = Path(tmp) / "smoke.yaml"
            proc.write_text(SMOKE)
            s = measure(str(proc), 1, ["--no-calibrate"])
    else:
        s = measure(args.procedure, args.rounds, [])
    print(f"labkit run {s['procedure']} on {s['cores']} cores ({s['machine']}), "
          f"load average {s['load_avg_before'][0]:.2f} before, {s['load_avg_after'][0]:.2f} after")
    print(f"cold (empty numba cache): {s['cold_s']:6.2f} s")
    print(f"warm (the cache it left): {s['warm_s']:6.2f} s")
    print(f"cold / warm             : {s['cold_over_warm']:6.2f}")
    print(json.dumps(s))
    return s


if __name__ == "__main__":
    main()
