"""Sample timing of static_20hz at real time: no backward time and no gap over 1.5 periods.

At the default speed (virtual time) the suite checks this on every run (tests/test_console.py,
tests/test_shipped_e2e.py): there the result cannot depend on the machine. At `--speed 1` it can: the
host polls the unit every 50 ms of wall time, so a host that stalls for more than 25 ms makes a
gap that no code change can prevent. That is why this check lives here and not in the suite:
run it on the lab's PC, idle, as an acceptance check.

The default is the shipped static_20hz with its record cut to 60 s (about 90 s of wall time with
its 30 s warm-up); `--full` runs the shipped procedure as it is (about 11 min).

    python validation/realtime_timing.py [--full] [--seed 1] [--out DIR]

The last line is JSON: the timing counters, the wall time and whether they pass.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the whole shipped procedure (10 min record)")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    ap.add_argument("--out", help="folder for the session (default: a temporary folder)")
    a = ap.parse_args(argv)

    from labkit.procedure.resolve import shipped_dir
    from labkit.session.store import SessionStore

    work = Path(a.out or tempfile.mkdtemp(prefix="labkit-realtime-"))
    work.mkdir(parents=True, exist_ok=True)
    proc = shipped_dir() / "static_20hz.yaml"
    if not a.full:
        short = work / "static_20hz_60s.yaml"
        short.write_text(proc.read_text().replace("duration_s: 600", "duration_s: 60"))
        proc = short
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "labkit", "run", str(proc), "--speed", "1",
                        "--seed", str(a.seed), "--no-calibrate", "--quiet", "--out", str(work)],
                       capture_output=True, text=True)
    wall_s = time.monotonic() - t0
    print(r.stdout, end="")
    if r.returncode != 0:
        print(r.stderr, end="", file=sys.stderr)
        print(json.dumps({"ok": False, "exit_code": r.returncode, "wall_s": round(wall_s, 1)}))
        return 1
    s = SessionStore.open(r.stdout.strip().splitlines()[-1])
    t = s.timing
    ok = t["backward"] == 0 and t["gaps"] == 0
    print(f"static_20hz at --speed 1: {t['samples']} samples, {t['backward']} backward, "
          f"{t['gaps']} gaps, {t['duplicates']} duplicates, longest interval "
          f"{1e3 * t['longest_interval_s']:.1f} ms (a gap is over {1.5 * 50:.0f} ms); "
          f"{'PASS' if ok else 'FAIL'}")
    print(json.dumps({"ok": ok, "full": a.full, "wall_s": round(wall_s, 1), "samples": t["samples"],
                      "backward": t["backward"], "gaps": t["gaps"], "duplicates": t["duplicates"],
                      "longest_interval_ms": round(1e3 * t["longest_interval_s"], 2),
                      "session": str(s.path)}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
