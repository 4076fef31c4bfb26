"""The GPS-IMU time offset of a recorded simulated drive, against the simulators' truth.

A field session places the IMU samples (the unit's counter through the clock model) and the
receiver's epochs (receiver time through the stored alignment) on one session clock. For a
simulated drive the session also keeps what the simulators did (metadata `sim_truth`): the IMU
unit's counter (start value, tick, power-on instant, 133 Hz sample grid) and the drive's receiver
(its clock offset), so each sample's and each epoch's true instant is known. The offset is
(GPS epoch time error) - (IMU sample time error), medians over the record: what the navigator
sees as the receiver's fixes sitting early (< 0) or late (> 0) against the IMU. The session
clock's own origin cancels out of it.

Run live, at real time, through the simulators' ptys while the machine is as loaded as it is:

    python validation/field_timing.py [--scenario short] [--seed 4] [--speed 1] [--out DIR]
                                      [--reply-latency-ms 20,70] [--latch-ms 0]
    python validation/field_timing.py --session SESSION.h5      # measure a recorded session

By default the simulated unit's replies reach the host 20-70 ms after their G (many after the
next G: a USB adapter on a busy PC), which a receive-time stamp would carry into the offset;
`--reply-latency-ms 0,0` gives the bare pty; `--virtual` runs in virtual time. `--latch-ms`:
the unit takes the sample it answers with this long after the G (the station's units entry is
told, so the offset should stay 0).

At `--speed 1` the result can depend on the machine (the host stamps when it sends each poll;
the simulated unit answers when its process is scheduled), which is why this is a validation
script and not a test: tests/test_field_timing.py checks the same figure in virtual time. The
last line is JSON: the offset, its parts, the machine, its load and whether it passes (|offset|
within 10 ms). Figures: docs/gps.md, "The GPS-IMU offset".
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

OFFSET_MAX_S = 0.010          # the requirement: GPS-IMU offset within 10 ms of the truth


@dataclass(frozen=True)
class TimeErrors:
    """Session time minus true time, per stream (seconds; medians and spreads)."""

    imu_median_s: float           # IMU samples' t_s - true sample instant
    imu_p05_s: float
    imu_p95_s: float
    imu_samples: int
    gps_median_s: float           # receiver epochs' t_s - true epoch instant
    gps_p95_abs_s: float
    gps_epochs: int
    offset_s: float               # gps_median_s - imu_median_s: the fixes' lateness vs the IMU
    clock_basis: str              # how the IMU times were got (the clock model's basis)
    clock_uncertainty_s: float | None   # the uncertainty the session records for them

    def to_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) and math.isfinite(v) else v)
                for k, v in asdict(self).items()}


def imu_true_times(counter_ext, t_host_s, truth: dict, t0_s: float) -> np.ndarray:
    """Each sample's true instant on the session clock, from the simulated unit's counter: its
    value is counter0 + floor((t - t_on) / tick) at the sample instant t = t_on + k / f_s. The
    whole wraps before the first sample come from its host time (within a wrap of the truth)."""
    tick, c0 = float(truth["tick_s"]), int(truth["counter0"])
    roll, t_on = int(truth["counter_rollover"]), float(truth["t_power_on_s"])
    fs = float(truth["output_rate_hz"])
    if int(truth.get("counter_step", 1)) != 1:
        raise ValueError("only a counter that counts up is measured here")
    c = np.asarray(counter_ext, np.int64)
    raw0 = int(c[0]) % roll
    approx = (float(t_host_s[0]) + t0_s - t_on) / tick          # ticks since power-on, roughly
    base = (raw0 - c0) % roll
    wraps = round((approx - base) / roll)
    ticks = base + roll * wraps + (c - c[0])
    k = np.ceil(ticks * (fs * tick) - 1e-7)                       # the grid sample of that tick
    return t_on + k / fs - t0_s


def gps_true_times(g, drive: dict, start_posix_s: float, t0_s: float) -> np.ndarray:
    """Each epoch's true instant on the session clock: the receiver's UTC (exact in the
    simulation) less its clock offset is world time."""
    from labkit.session.gps import receiver_elapsed_s

    t_world = (receiver_elapsed_s(np.asarray(g.utc_s, float), np.asarray(g.utc_sod_s, float),
                                  start_posix_s) - float(drive["gps_clock_offset_s"]))
    return t_world - t0_s


def time_errors(path) -> TimeErrors:
    """The IMU's and the receiver's time errors in a recorded simulated drive."""
    from labkit.session.gps import read_gps
    from labkit.session.store import SessionStore
    from labkit.sim.scenario import Scenario

    s = SessionStore.open(path)
    md = s.meta["metadata"]
    truth = md.get("sim_truth") or {}
    if not truth.get("drive") or md.get("sim_world_t0_s") is None:
        raise SystemExit(f"{path}: not a simulated drive (no sim_truth.drive)")
    t0 = float(md["sim_world_t0_s"])
    imu = s.imu
    t_true = imu_true_times(imu.counter_ext, imu.t_host_s, truth["imu"], t0)
    e_imu = np.asarray(imu.t_s, float) - t_true
    e_imu = e_imu[np.isfinite(e_imu)]
    g = read_gps(path)
    start = Scenario.model_validate(truth["drive"]["scenario_model"]).start_posix_s
    e_gps = np.asarray(g.t_s, float) - gps_true_times(g, truth["drive"], start, t0)
    e_gps = e_gps[np.isfinite(e_gps)]
    cm = s.clock_model or {}
    unc = cm.get("uncertainty_s")
    im, gm = float(np.median(e_imu)), float(np.median(e_gps))
    return TimeErrors(im, float(np.quantile(e_imu, 0.05)), float(np.quantile(e_imu, 0.95)),
                      int(e_imu.size), gm, float(np.quantile(np.abs(e_gps - gm), 0.95)),
                      int(e_gps.size), gm - im, str(cm.get("basis", "")),
                      float(unc) if unc is not None else None)


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "load_1_5_15": [round(x, 2) for x in load]}


def station_text(reply_latency_ms: tuple[float, float], latch_ms: float,
                 native_rate_hz: float = 133.0) -> str:
    """A station whose simulated unit answers with the given latch and reply latency, and whose
    units entry knows the unit's mean response delay (the newest sample at the latch)."""
    lo, hi = (x / 1e3 for x in reply_latency_ms)
    delay = latch_ms / 1e3 - 0.5 / native_rate_hz
    return ("imu:\n  port: sim\n  units:\n    default:\n"
            f"      poll_delay_s: {delay!r}\n      sim_errors:\n"
            f"        poll_latch_s: {latch_ms / 1e3!r}\n"
            f"        read_latency_min_s: {lo!r}\n        read_latency_max_s: {hi!r}\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="short", help="the drive (built-in name or file)")
    ap.add_argument("--seed", type=int, default=4, help="simulator seed (default 4)")
    ap.add_argument("--speed", type=float, default=1.0, help="clock speed (default 1: real time)")
    ap.add_argument("--virtual", action="store_true", help="virtual time instead (as the tests)")
    ap.add_argument("--out", help="folder for the session (default: a temporary folder)")
    ap.add_argument("--session", help="measure this recorded session instead of running one")
    ap.add_argument("--reply-latency-ms", default="20,70",
                    help="the simulated replies reach the host LO..HI ms after their G (20,70)")
    ap.add_argument("--latch-ms", type=float, default=0.0,
                    help="the simulated unit takes its sample this long after the G (0)")
    a = ap.parse_args(argv)
    latency = tuple(float(x) for x in a.reply_latency_ms.split(","))

    before = machine()
    wall_s = None
    if a.session:
        path = Path(a.session)
    else:
        work = Path(a.out or tempfile.mkdtemp(prefix="labkit-field-timing-"))
        work.mkdir(parents=True, exist_ok=True)
        station = work / "station.yaml"
        station.write_text(station_text(latency, a.latch_ms))
        t_start = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "labkit", "run", "field_gps.yaml", "--station",
                            str(station), "--scenario", a.scenario,
                            *([] if a.virtual else ["--speed", f"{a.speed:g}"]),
                            "--seed", str(a.seed), "--quiet", "--out", str(work)],
                           capture_output=True, text=True)
        wall_s = time.monotonic() - t_start
        print(r.stdout, end="")
        if r.returncode != 0:
            print(r.stderr, end="", file=sys.stderr)
            print(json.dumps({"ok": False, "exit_code": r.returncode, "wall_s": round(wall_s, 1)}))
            return 1
        path = Path(r.stdout.strip().splitlines()[-1])
    e = time_errors(path)
    after = machine()
    ok = abs(e.offset_s) <= OFFSET_MAX_S
    print(f"GPS-IMU offset {1e3 * e.offset_s:+.2f} ms (receiver epochs {1e3 * e.gps_median_s:+.2f} "
          f"ms, IMU samples {1e3 * e.imu_median_s:+.2f} ms [5-95 %: {1e3 * e.imu_p05_s:+.2f} .. "
          f"{1e3 * e.imu_p95_s:+.2f}] from the truth; {e.imu_samples} samples, {e.gps_epochs} "
          f"epochs); IMU times: {e.clock_basis}; load {before['load_1_5_15'][0]:.2f} -> "
          f"{after['load_1_5_15'][0]:.2f} on {after['cpus']} cores; "
          f"{'PASS' if ok else 'FAIL'} (within {1e3 * OFFSET_MAX_S:.0f} ms)")
    print(json.dumps({"ok": ok, **e.to_dict(), "speed": None if a.virtual else a.speed,
                      "scenario": a.scenario, "seed": a.seed,
                      "reply_latency_ms": None if a.session else list(latency),
                      "latch_ms": None if a.session else a.latch_ms,
                      "wall_s": None if wall_s is None else round(wall_s, 1),
                      "machine_before": before, "machine_after": after, "session": str(path)}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
