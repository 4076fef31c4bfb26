"""Wall time of `labkit run procedures/static_133hz.yaml` on the built-in simulators.

Prints the wall time, the procedure's own time, their ratio, and the resident memory of the
labkit process sampled through the run (it should stay flat as the record grows). The peer is the
procedure itself at real time: a ratio of 60 means sixty times faster than the bench. In the same
run it times a procedure that only closes and opens the interlocks (start-up, identification,
guardian, session, end): the difference is the run proper, whose ratio is printed too.
Usage: python benchmarks/run_speed.py [PROCEDURE] [extra labkit run args...]
       python benchmarks/run_speed.py --smoke     # a 5 s record and one empty run: it runs
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


EMPTY = "name: empty\nsteps:\n  - servo: on\n  - servo: off\n"
# --smoke: the shortest procedure with a record (also watch_overhead.py's)
SMOKE = ("name: smoke\nsteps:\n  - servo: on\n"
         "  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}\n"
         "  - imu: {mode: continuous}\n  - record: {duration_s: 5, label: static}\n"
         "  - servo: off\n")


def _wall(cmd) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"labkit run failed ({r.returncode}): {r.stderr[-400:]}")
    return time.perf_counter() - t0


def main(argv):
    smoke = "--smoke" in argv
    if smoke:
        with tempfile.TemporaryDirectory() as tmp:
            proc = Path(tmp) / "smoke.yaml"
            proc.write_text(SMOKE)
            return run(str(proc), [a for a in argv if a != "--smoke"], empty_runs=1)
    return run(argv[0] if argv else str(ROOT / "procedures" / "static_133hz.yaml"), argv[1:])


def run(proc_file: str, extra: list, empty_runs: int = 2):
    sys.path.insert(0, str(ROOT))
    from labkit.procedure.plan import compile_plan
    from labkit.core.station import default_station

    plan = compile_plan(proc_file, default_station())
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "labkit", "run", proc_file, "--out", out, "--quiet",
               "--no-calibrate", *extra]
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        samples = []
        while p.poll() is None:
            samples.append((time.perf_counter() - t0, rss_kb(p.pid)))
            time.sleep(0.25)
        wall = time.perf_counter() - t0
        stdout, stderr = p.communicate()
        if p.returncode != 0:
            print(stdout, stderr)
            raise SystemExit(f"labkit run failed ({p.returncode})")
        size = Path(stdout.strip().splitlines()[-1]).stat().st_size
    with tempfile.TemporaryDirectory() as out:
        empty = Path(out) / "empty.yaml"
        empty.write_text(EMPTY)
        fixed = min(_wall([sys.executable, "-m", "labkit", "run", str(empty), "--out", out,
                           "--quiet", "--no-calibrate", *extra]) for _ in range(empty_runs))
    rss = [kb for _, kb in samples if kb]
    quart = [rss[min(len(rss) - 1, int(f * len(rss)))] for f in (0.25, 0.5, 0.75, 0.99)] if rss else []
    summary = {
        "procedure": Path(proc_file).name,
        "procedure_s": round(plan.total_duration_s, 1),
        "wall_s": round(wall, 2),
        "speedup_vs_real_time": round(plan.total_duration_s / wall, 1),
        "fixed_s": round(fixed, 2),
        "run_phase_speedup": round(plan.total_duration_s / max(wall - fixed, 1e-3), 1),
        "rss_mb_at_25_50_75_99pct": [round(k / 1024, 1) for k in quart],
        "session_mb": round(size / 2**20, 2),
    }
    print(f"procedure {summary['procedure']}: {plan.total_duration_s:.1f} s of procedure time")
    print(f"wall time {wall:.2f} s  ->  {summary['speedup_vs_real_time']}x real time "
          f"(goal: 150x)")
    print(f"start-up and end (an empty procedure): {fixed:.2f} s; the run proper "
          f"{wall - fixed:.2f} s  ->  {summary['run_phase_speedup']}x real time")
    print(f"labkit RSS through the run (MB): {summary['rss_mb_at_25_50_75_99pct']}")
    print(f"session file {summary['session_mb']} MB")
    print(json.dumps(summary))


if __name__ == "__main__":
    main(sys.argv[1:])
