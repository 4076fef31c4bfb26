"""The full model through `labkit run` and `labkit calibrate` on a simulated unit whose counter
wraps every 3 samples and whose bytes reach the host in bursts of 5-15 samples, 10-80 ms late:
the bench where a counter unwrapped from one step per read added whole wraps and put the next
table motion into the records. Scored against the simulator's truth.

Per seed: `labkit run PROCEDURE --seed S` on the simulators with that unit (a station whose
units entry sets sim_errors: counter_tick_s, read_*), the counter's steps (any whole wrap
invented shows as a step of 65536 + 21845 ticks), `labkit calibrate --store` (the result
stored and read back), and z = (estimate - truth) / sigma of every estimated parameter. Pooled
over the seeds: the largest |z| and the z standard deviation. Exits non-zero unless every
|z| <= 3.5, the pooled std lies in 0.8-1.25, no wrap was invented and every stored result
reads back as written. The last line is JSON.

    python validation/timing_full_model.py [--procedure rate_transfer|full_cal] [--seeds 1,2,3,4,5]
                                           [--out DIR]

A seed of rate_transfer (48 records, 39 parameters) takes 1-2 min on a two-core machine.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WRAP_SAMPLES = 3
Z_MAX, STD_BAND = 3.5, (0.8, 1.25)


def run(args, env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labkit", *map(str, args)], env=env,
                          capture_output=True, text=True, cwd=ROOT)


def one_seed(seed: int, procedure: str, out: Path, env) -> dict:
    from labkit.calib import fullmodel as fm
    from labkit.calib.full_run import sim_truth_params, stored_full_model
    from labkit.flows.calibrate import calibrate_with_model
    from labkit.session.store import SessionStore
    from labkit.testing import badly_timed_station

    station = out / "station.yaml"
    station.write_text(badly_timed_station(WRAP_SAMPLES, samples=(5, 15),
                                           latency_s=(0.010, 0.080)))
    r = run(["run", procedure, "--station", station, "--seed", seed, "--out", out / f"s{seed}",
             "--no-calibrate", "--quiet"], env)
    if r.returncode != 0:
        raise SystemExit(f"seed {seed}: labkit run failed ({r.returncode}):\n{r.stderr[-2000:]}")
    path = r.stdout.strip().splitlines()[-1]
    s = SessionStore.open(path)
    steps = np.unique(np.diff(s.imu.counter_ext))
    invented = int(np.count_nonzero(np.diff(s.imu.counter_ext) > 65536 // WRAP_SAMPLES + 2))
    cal = calibrate_with_model(path, store=True, reuse=False)
    again = stored_full_model(SessionStore.open(path))
    reread = again is not None and json.dumps(again, sort_keys=True) == json.dumps(
        json.loads(json.dumps(cal.full_model)), sort_keys=True)
    truth = sim_truth_params(s)
    m = cal.model
    idx = m.estimated
    z = (m.params[idx] - truth[idx]) / m.sigmas()[idx]
    worst = int(np.argmax(np.abs(z)))
    return {"seed": seed, "session": path, "samples": len(s.imu.t_s),
            "time_basis": s.imu.time_basis, "counter_steps": steps.tolist(),
            "invented_wraps": invented, "stored_and_reread": bool(reread),
            "refused_records": cal.full_model.get("refused_records"),
            "n_params": int(idx.size), "z": z.tolist(), "max_abs_z": float(np.abs(z).max()),
            "worst": fm.NAMES[idx[worst]], "z_std": float(z.std()), "z_mean": float(z.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procedure", default="rate_transfer", choices=["rate_transfer", "full_cal"])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    out = Path(a.out or tempfile.mkdtemp(prefix="labkit-timing-"))
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rows = []
    for seed in (int(x) for x in a.seeds.split(",")):
        row = one_seed(seed, a.procedure, out, env)
        rows.append(row)
        print(f"seed {seed}: {row['samples']} samples, times from the {row['time_basis']}, "
              f"counter steps {row['counter_steps']}, {row['invented_wraps']} wraps invented, "
              f"{row['n_params']} parameters: max |z| {row['max_abs_z']:.2f} ({row['worst']}), "
              f"z std {row['z_std']:.3f}, mean {row['z_mean']:+.3f}; stored and re-read "
              f"{'yes' if row['stored_and_reread'] else 'NO'}; refused records "
              f"{row['refused_records'] or 'none'}", flush=True)
    z = np.concatenate([r["z"] for r in rows])
    summary = {"procedure": a.procedure, "seeds": [r["seed"] for r in rows], "n_z": int(z.size),
               "max_abs_z": float(np.abs(z).max()), "pooled_z_std": float(z.std()),
               "pooled_z_mean": float(z.mean()),
               "invented_wraps": sum(r["invented_wraps"] for r in rows),
               "all_reread": all(r["stored_and_reread"] for r in rows)}
    ok = (summary["max_abs_z"] <= Z_MAX and STD_BAND[0] <= summary["pooled_z_std"] <= STD_BAND[1]
          and summary["invented_wraps"] == 0 and summary["all_reread"])
    print(f"pooled over {len(rows)} seeds: {z.size} z-scores, max |z| "
          f"{summary['max_abs_z']:.2f} (goal <= {Z_MAX}), z std {summary['pooled_z_std']:.3f} "
          f"(goal {STD_BAND[0]}-{STD_BAND[1]}), mean {summary['pooled_z_mean']:+.3f}; "
          f"{'PASS' if ok else 'FAIL'}")
    print(json.dumps({**summary, "pass": ok}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
