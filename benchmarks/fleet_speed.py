"""Fleet speed: `labkit calibrate --workers N` over many sessions, 1 worker against 2.

Makes N simulated sessions once (60-120 s static records at 50-133 Hz with injected biases,
written with SessionWriter) and keeps them under a cache folder; then, in one run, calibrates
them all in this process (the per-session cost) and on a LocalCluster of 1 and of 2 workers
through labkit.core.fleet, the path `labkit calibrate --workers` takes (a worker opens each file by
path and sends back the result document); in this process it runs the same job function, as
`labkit calibrate` without --workers does. Prints the times, the 2-worker speedup (goal >= 1.8x
on a 2-core machine), the overheads, the projection to 10,000 sessions, and JSON last.

    python benchmarks/fleet_speed.py [--sessions 200] [--cache DIR] [--rebuild] [--smoke]

--smoke: 3 sessions of 10 s in a temporary folder, one round on 2 workers only: the script runs
end to end, its times mean nothing.

Cluster start and each worker's first calibration (imports, compiled-kernel cache load) are
timed apart from the batch: they are paid once per cluster, not per session. The machine is
shared, so the 1- and 2-worker runs alternate (--repeats rounds) and each keeps its fastest
batch: interference only ever adds time.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import tempfile
import time
from datetime import datetime, timedelta, timezone

import numpy as np

import labkit
from labkit.core import fleet
from labkit.flows.calibrate import CalibrateJob, calibrate_job
from labkit.testing.synth import make_session
from labkit.session.writer import SessionWriter

GOAL = 1.8
CACHE_VERSION = 2
STATION = "imu: {native_rate_hz: 133.0}\n"


def default_cache() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "labkit" / "fleet_speed"


def session_spec(k: int, smoke: bool = False) -> dict:
    rng = np.random.default_rng(1000 + k)
    return {"duration_s": 10.0 if smoke else float(rng.choice([60.0, 90.0, 120.0])),
            "rate_hz": float(rng.choice([50.0, 100.0, 133.0])),
            "accel": (0.03 * rng.standard_normal(3)).tolist(),
            "gyro": (0.25 * rng.standard_normal(3)).tolist(), "seed": k}


def write_one(out: pathlib.Path, k: int, smoke: bool = False) -> str:
    s = session_spec(k, smoke)
    data, _ = make_session(s["duration_s"], s["rate_hz"], s["accel"], s["gyro"], seed=s["seed"])
    n = len(data.t_s)
    w = SessionWriter.create(out, start_utc=datetime(2027, 1, 1, tzinfo=timezone.utc) + timedelta(hours=k),
                             procedure_name="bench", imu_serial=5000 + k % 10, mounting_id=f"M{k}",
                             procedure_text="name: bench\n", station_yaml=STATION,
                             metadata={"stream_mode": "continuous", "nominal_rate_hz": s["rate_hz"]},
                             background_flush=False)
    ticks = np.arange(n)                      # one counter tick a sample, as the unit counts
    w.append_imu(data.t_s, ticks % 65536, ticks, data.rate_dps, data.accel_mps2, np.full(n, 30.0))
    w.add_segment("static", "static", 0, float(data.t_s[0]), float(data.t_s[-1]))
    w.close("completed", "benchmark record")
    return str(w.path)


def sessions(cache: pathlib.Path, n: int, rebuild: bool,
             smoke: bool = False) -> tuple[list[str], float]:
    """The cached sessions (made if missing); returns (paths, seconds spent making them)."""
    manifest = cache / "manifest.json"
    want = {"version": CACHE_VERSION, "n": n, "labkit": labkit.__version__, "smoke": smoke}
    if not rebuild and manifest.exists():
        doc = json.loads(manifest.read_text())
        if doc.get("key") == want and all(pathlib.Path(p).exists() for p in doc["paths"]):
            return doc["paths"], 0.0
    shutil.rmtree(cache, ignore_errors=True)
    cache.mkdir(parents=True)
    t = time.perf_counter()
    paths = [write_one(cache, k, smoke) for k in range(n)]
    made = time.perf_counter() - t
    manifest.write_text(json.dumps({"key": want, "paths": paths}))
    return paths, made


def machine() -> dict:
    """What the figures were measured on: CPU model, cores, load, date (UTC)."""
    model = platform.processor() or platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "load_1min": round(os.getloadavg()[0], 2),
            "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M")}


def _warm() -> int:
    """Load what the first calibration on a worker would: imports, cached compiled kernels."""
    from labkit.calib.filter import FilterConfig, calibrate

    data, _ = make_session(2.0, 50.0)
    calibrate(data, FilterConfig())
    return os.getpid()


def jobs_of(paths: list[str]) -> list[CalibrateJob]:
    return [CalibrateJob(p, where=p, store_in_file=False, reuse=False) for p in paths]


def accel_biases(outcomes) -> list:
    bad = [o.error for o in outcomes if not o.ok]
    if bad:
        raise SystemExit(f"{len(bad)} calibrations failed: {bad[0]}")
    return [o.value["result"]["accel_bias"]["value"] for o in outcomes]


def on_cluster(paths: list[str], workers: int) -> dict:
    jobs = jobs_of(paths)
    t0 = time.perf_counter()
    with fleet.client(fleet.FleetOptions(workers=workers)) as c:
        t1 = time.perf_counter()
        c.run(_warm)
        t2 = time.perf_counter()
        outcomes = fleet.run(calibrate_job, jobs, dask_client=c, name="bench")
        t3 = time.perf_counter()
    t4 = time.perf_counter()
    return {"workers": workers, "start_s": t1 - t0, "warm_s": t2 - t1, "batch_s": t3 - t2,
            "stop_s": t4 - t3, "total_s": t4 - t0, "results": accel_biases(outcomes)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--cache", type=pathlib.Path, default=default_cache())
    ap.add_argument("--rebuild", action="store_true", help="make the sessions again")
    ap.add_argument("--repeats", type=int, default=2, help="alternating rounds of 1 and 2 workers")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, one round, a temporary cache")
    a = ap.parse_args(argv)
    if a.smoke:
        with tempfile.TemporaryDirectory(prefix="fleet_speed_") as tmp:
            return bench(pathlib.Path(tmp), 3, True, 1, smoke=True)
    return bench(a.cache, a.sessions, a.rebuild, a.repeats)


def bench(cache: pathlib.Path, n: int, rebuild: bool, repeats: int, smoke: bool = False) -> int:
    paths, made_s = sessions(cache, n, rebuild, smoke)
    mb = sum(pathlib.Path(p).stat().st_size for p in paths) / 1e6
    print(f"{len(paths)} sessions, {mb:.0f} MB under {cache}"
          + (f" (made now in {made_s:.0f} s)" if made_s else " (cached)"))
    _warm()
    t = time.perf_counter()
    here = accel_biases(fleet.run(calibrate_job, jobs_of(paths)))   # `labkit calibrate` alone
    serial_s = time.perf_counter() - t
    per = serial_s / len(paths)
    print(f"in this process: {serial_s:.1f} s, {1e3 * per:.0f} ms per session")
    runs = {}
    for _ in range(max(1, repeats)):
        for w in (2,) if smoke else (1, 2):
            r = on_cluster(paths, w)
            assert np.allclose(r.pop("results"), here, rtol=0, atol=1e-12), "cluster numbers differ"
            print(f"  round: {w} worker(s) batch {r['batch_s']:.1f} s", flush=True)
            if w not in runs or r["batch_s"] < runs[w]["batch_s"]:
                runs[w] = r
    runs.setdefault(1, runs[2])                  # --smoke: no 1-worker round, ratios of 1
    for w, r in sorted(runs.items()):
        print(f"{w} worker{'s' if w > 1 else ' '}: batch {r['batch_s']:.1f} s "
              f"({1e3 * r['batch_s'] / len(paths):.0f} ms per session); cluster start "
              f"{r['start_s']:.1f} s, worker warm-up {r['warm_s']:.1f} s, stop {r['stop_s']:.1f} s")
    speedup = runs[1]["batch_s"] / runs[2]["batch_s"]
    speedup_total = runs[1]["total_s"] / runs[2]["total_s"]
    over_s = runs[2]["start_s"] + runs[2]["warm_s"] + runs[2]["stop_s"]
    dask_per = runs[1]["batch_s"] / len(paths) - per          # scheduling + transfer, per session
    proj = {w: 1e4 * (per + dask_per) / w + over_s for w in (2, 16, 64)}
    print(f"speedup, 2 workers over 1: {speedup:.2f}x on the batch (goal >= {GOAL}x), "
          f"{speedup_total:.2f}x including cluster start and stop")
    print(f"dask cost per session (1-worker batch minus in-process): {1e3 * dask_per:+.1f} ms")
    def span(v: float) -> str:
        return f"~{v / 60:.0f} min" if v >= 120 else f"~{v:.0f} s"

    print("10,000 sessions: " + ", ".join(f"{w} workers {span(v)}" for w, v in proj.items())
          + f" (per-session {1e3 * (per + dask_per):.0f} ms x 10,000 / workers + {over_s:.0f} s "
            "start-up)")
    where = machine()
    print(f"measured on {where['cpu']} x {where['cpu_count']}, load {where['load_1min']}, "
          f"{where['date_utc']} UTC")
    print(json.dumps({"sessions": len(paths), "machine": where, "repeats": repeats,
                      "per_session_s": round(per, 4), "dask_per_session_s": round(dask_per, 4),
                      "batch_1_worker_s": round(runs[1]["batch_s"], 2),
                      "batch_2_workers_s": round(runs[2]["batch_s"], 2),
                      "speedup": round(speedup, 3), "speedup_with_startup": round(speedup_total, 3),
                      "goal": GOAL, "goal_met": bool(speedup >= GOAL),
                      "cluster_overhead_s": round(over_s, 2),
                      "projection_10000_s": {str(w): round(v) for w, v in proj.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
