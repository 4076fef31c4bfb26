"""Long records: record a day (or `--hours H`) at 133 Hz on the simulators in virtual time, then
calibrate it, take its Allan deviation and build its report, each in a fresh process.

Prints the recording process's resident memory over the record (from its own samples, in the
session's end record), and for calibrate, Allan and report the wall and CPU time and the peak
resident memory of their process. Peers in the same run: the full-rate filter on the first hour,
extrapolated to the record (against the averaged-increment calibration), and allantools.oadev on
one axis of the record, up to 2^24 samples (against the compiled sum). JSON on the last line.

    python benchmarks/long_record.py [--hours 24] [--out DIR] [--session PATH] [--smoke]

--session skips the record and measures an existing session (its memory trace included).
The 24 h record takes about 45 min of wall time and 1.2 GB of disk. --smoke records 20 s after
a 5 s warm-up: every step runs, the figures mean nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import psutil

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROCEDURE = ROOT / "labkit" / "data" / "procedures" / "allan_24h.yaml"


def procedure_for(hours: float, folder: pathlib.Path, warmup_s: float = 60.0) -> pathlib.Path:
    """The shipped day-long procedure, or the same with a shorter warm-up and `hours` of record."""
    if hours == 24:
        return PROCEDURE
    text = PROCEDURE.read_text()
    text = text.replace("duration_s: 1800", f"duration_s: {warmup_s:g}")
    text = text.replace("duration_s: 86400", f"duration_s: {hours * 3600:g}")
    text = text.replace("name: allan_24h", f"name: allan_{hours:g}h")
    p = folder / f"allan_{hours:g}h.yaml"
    p.write_text(text)
    return p


def measured(cmd: list[str], env=None) -> dict:
    """Run cmd; its wall and CPU seconds, peak RSS (MB, from the kernel's accounting of that
    one child) and output."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env, cwd=ROOT)
    out_parts, err_parts = [], []
    import threading

    def drain(stream, into):
        for line in stream:
            into.append(line)
    th = [threading.Thread(target=drain, args=(p.stdout, out_parts), daemon=True),
          threading.Thread(target=drain, args=(p.stderr, err_parts), daemon=True)]
    for t in th:
        t.start()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    for t in th:
        t.join()
    wall = time.perf_counter() - t0
    out, err = "".join(out_parts), "".join(err_parts)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{out}\n{err}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": ru.ru_maxrss / 1e3,
            "stdout": out, "stderr": err}


def record(hours: float, out: pathlib.Path, warmup_s: float = 60.0) -> tuple[str, dict]:
    """`labkit run` of the procedure; the run's and the simulators' RSS sampled from outside."""
    proc = procedure_for(hours, out, warmup_s)
    cmd = [sys.executable, "-m", "labkit", "run", str(proc), "--out", str(out), "--seed", "7",
           "--no-calibrate", "--quiet"]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    me = psutil.Process(p.pid)
    sims_mb = []
    while p.poll() is None:
        try:
            sims_mb.append(sum(c.memory_info().rss for c in me.children(recursive=True)) / 1e6)
        except psutil.Error:
            pass
        time.sleep(min(5.0, 0.1 + 0.1 * len(sims_mb)))
    text = p.stdout.read()
    if p.returncode not in (0,):
        raise SystemExit(f"labkit run failed ({p.returncode}):\n{text}")
    path = text.strip().splitlines()[-1]
    return path, {"wall_s": time.perf_counter() - t0,
                  "simulators_rss_mb_first_last": [sims_mb[0], sims_mb[-1]] if sims_mb else None}


ALLAN = """
import json, sys, time, resource
t0, c0 = time.perf_counter(), time.process_time()
from labkit.session.store import SessionStore
from labkit.report.allan_long import long_allan_set
from labkit.report.long_record import allan_rows
s = SessionStore.open(sys.argv[1], lazy_imu=True)
a, b, note = allan_rows(s.imu, s.segments)
curves = long_allan_set(s.imu, a, b, sys.argv[1])
g = curves["gyro"][0]
print(json.dumps({"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                  "samples": b - a, "taus": len(g.tau_s), "tau_max_s": float(g.tau_s[-1]),
                  "record": note, "gyro_x_coefficients": g.coefficients}, default=float))
"""

PEERS = """
import dataclasses, json, sys, time
import numpy as np, allantools
from labkit.calib.data import calib_input
from labkit.calib.filter import FilterConfig, calibrate
from labkit.calib.run import STATIC_AVERAGE_S
from labkit.session.store import ImuRecord, SessionStore
from labkit.report.allan_long import frequency_to_phase, oadev_phase, octave_factors
s = SessionStore.open(sys.argv[1], lazy_imu=True)
n_total = len(s.imu)
hour = int(3600 * s.nominal_rate_hz)
t = s.imu.column("t_s", stop=hour)
rate, acc = s.imu.column("rate_dps", stop=hour), s.imu.column("accel_mps2", stop=hour)
cut = dataclasses.replace(               # the session with its first hour in memory
    s, imu=ImuRecord(t, t, np.zeros(len(t), np.uint16), None, rate, acc, np.zeros(len(t)), ""),
    segments=tuple(dataclasses.replace(g, t_end_s=min(g.t_end_s, float(t[-1])))
                   for g in s.segments if g.t_start_s < t[-1]))
data = calib_input(cut)
calibrate(data, FilterConfig())              # compiled code loaded before timing
c0 = time.process_time()
full = calibrate(data, FilterConfig())
c_full = time.process_time() - c0
c0 = time.process_time()
red = calibrate(data, FilterConfig(static_average_s=STATIC_AVERAGE_S))
c_red = time.process_time() - c0
y = s.imu.column("rate_dps", axis=0, stop=1 << 24)
m = octave_factors(len(y), s.nominal_rate_hz)
fs = s.nominal_rate_hz
c0 = time.process_time()
allantools.oadev(y, rate=fs, data_type="freq", taus=m / fs)
c_at = time.process_time() - c0
oadev_phase(frequency_to_phase(y[:1000], fs), m[:2], fs)          # compiled code loaded
c0 = time.process_time()
oadev_phase(frequency_to_phase(y, fs), m, fs)
c_k = time.process_time() - c0
sd = full.accel_bias_sigma_mps2
print(json.dumps({
    "hour_samples": len(data.t_s), "full_rate_cpu_s_hour": c_full, "reduced_cpu_s_hour": c_red,
    "full_rate_extrapolated_cpu_s": c_full * n_total / len(data.t_s),
    "reduced_over_full": {
        "accel_bias_sigma_ratio": (red.accel_bias_sigma_mps2 / sd).tolist(),
        "accel_bias_diff_in_sigma": ((red.accel_bias_mps2 - full.accel_bias_mps2) / sd).tolist()},
    "peer_samples": len(y), "allantools_oadev_cpu_s": c_at, "compiled_oadev_cpu_s": c_k}))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--out", type=pathlib.Path, help="folder for the session and report "
                    "(default: a temporary folder, removed at the end)")
    ap.add_argument("--session", help="measure this session instead of recording one")
    ap.add_argument("--smoke", action="store_true", help="20 s of record: every step, tiny")
    a = ap.parse_args(argv)
    if a.smoke:
        a.hours = 20 / 3600
    tmp = None if a.out else tempfile.TemporaryDirectory(prefix="long_record_")
    out = a.out or pathlib.Path(tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {}
    if a.session:
        path = a.session
    else:
        print(f"recording {a.hours:g} h at 133 Hz on the simulators (virtual time) ...", flush=True)
        path, rec = record(a.hours, out, warmup_s=5.0 if a.smoke else 60.0)
        summary["record"] = rec
    from labkit.session.store import SessionStore
    s = SessionStore.open(path, lazy_imu=True)
    mem = s.end.get("data_quality", {}).get("memory") or {}
    duration_s = s.end.get("data_quality", {}).get("samples", len(s.imu)) / s.nominal_rate_hz
    print(f"session {path}: {len(s.imu)} samples, {duration_s / 3600:.2f} h, "
          f"{pathlib.Path(path).stat().st_size / 1e6:.0f} MB, status {s.status}")
    if mem:
        print("recording process resident memory (its own samples):")
        for t, r in list(zip(mem["t_s"], mem["rss_mb"]))[::max(1, len(mem["t_s"]) // 25)]:
            print(f"  t = {t / 3600:6.2f} h   {r:7.1f} MB")
        if mem.get("settled_rss_mb") is not None:        # a record past its first minute
            print(f"  after the first minute: {mem['settled_rss_mb']:.1f} MB -> at most "
                  f"{mem['max_rss_after_mb']:.1f} MB: growth {mem['growth_after_settle_mb']:.1f} MB")
    if "record" in summary:
        rec = summary["record"]
        print(f"  record: {rec['wall_s']:.0f} s of wall time, "
              f"{duration_s / rec['wall_s']:.0f}x real time; simulators "
              f"{rec['simulators_rss_mb_first_last']} MB (first, last)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    py = [sys.executable]
    print("calibrate ...", flush=True)
    cal = measured(py + ["-m", "labkit", "calibrate", path, "--json", "--recompute"], env)
    res = json.loads(cal["stdout"].strip().splitlines()[-1])
    print(f"  calibrate: {cal['wall_s']:.1f} s wall, {cal['cpu_s']:.1f} s CPU, peak "
          f"{cal['peak_rss_mb']:.0f} MB; accel bias {res['accel_bias']['value']} +- "
          f"{res['accel_bias']['sigma']} m/s^2")
    print("Allan deviation ...", flush=True)
    al = measured(py + ["-c", ALLAN, path], env)
    ad = json.loads(al["stdout"].strip().splitlines()[-1])
    print(f"  Allan (6 axes, {ad['taus']} octave taus to {ad['tau_max_s']:.0f} s): "
          f"{ad['seconds']:.1f} s in process ({al['wall_s']:.1f} s with start-up), "
          f"peak {al['peak_rss_mb']:.0f} MB")
    print("report ...", flush=True)
    rep = measured(py + ["-m", "labkit", "report", path, "-o", str(out / "report")], env)
    print(f"  report (calibration included): {rep['wall_s']:.1f} s wall, peak "
          f"{rep['peak_rss_mb']:.0f} MB")
    print("peers on the first hour ...", flush=True)
    pe = measured(py + ["-c", PEERS, path], env)
    peers = json.loads(pe["stdout"].strip().splitlines()[-1])
    print(f"  full-rate filter: {peers['full_rate_cpu_s_hour']:.1f} s CPU for the first hour, "
          f"{peers['full_rate_extrapolated_cpu_s']:.0f} s for the record; averaged increments "
          f"{peers['reduced_cpu_s_hour']:.2f} s for the hour "
          f"({peers['full_rate_cpu_s_hour'] / peers['reduced_cpu_s_hour']:.0f}x)")
    print(f"  allantools.oadev on one axis ({peers['peer_samples']} samples): "
          f"{peers['allantools_oadev_cpu_s']:.2f} s CPU, compiled sum "
          f"{peers['compiled_oadev_cpu_s']:.2f} s "
          f"({peers['allantools_oadev_cpu_s'] / peers['compiled_oadev_cpu_s']:.1f}x)")
    summary.update({
        "session": path, "samples": len(s.imu), "hours": duration_s / 3600,
        "recorder_memory": {k: mem.get(k) for k in ("settled_rss_mb", "max_rss_after_mb",
                                                     "growth_after_settle_mb")},
        "calibrate": {k: cal[k] for k in ("wall_s", "cpu_s", "peak_rss_mb")},
        "allan": {"in_process_s": ad["seconds"], "cpu_s": ad["cpu_s"], "wall_s": al["wall_s"],
                  "peak_rss_mb": al["peak_rss_mb"], "taus": ad["taus"]},
        "report": {k: rep[k] for k in ("wall_s", "cpu_s", "peak_rss_mb")},
        "peers": peers,
        "machine_load_1min": os.getloadavg()[0]})
    print(json.dumps(summary, default=float))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
