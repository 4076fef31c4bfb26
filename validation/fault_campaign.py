"""Fault campaign: every exit path at real time, kill -9 trials, a refused stop, a full disk, two
runs against one table, a table found live, byte corruption and fuzzed bad input, with figures.

    python validation/fault_campaign.py                    # everything, 20 kill -9 trials,
                                                           # 1000 fuzzed inputs
    python validation/fault_campaign.py --kills 5 --fuzz 200 --seed 3 --only exits,kills

Exit paths run at --speed 1: the simulators' clock is the host's monotonic clock, so the time
from the event to the safe state read back, taken from the table simulator's log, is wall time
(the event: a fault's scheduled instant, a signal's or a kill's host instant placed on that
clock). These figures depend on the machine and its load; tests/test_run_*.py check the same
paths in virtual time, where the bounds are exact. Prints one line per trial, a Markdown table
of the figures (docs/reliability.md quotes it), and a JSON summary as the last line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import statistics
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "validation"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from campaign import bench, crash, disk, exits, monitor  # noqa: E402
from campaign.corruption import corruption_run  # noqa: E402

from labkit.core.station import default_station  # noqa: E402
from labkit.procedure.plan import compile_plan  # noqa: E402

PARTS = ("exits", "refused", "monitor", "disk", "kills", "bench", "corruption", "fuzz")
# The safety monitor's requirements (docs/reliability.md) that its paths are held to at x1.
MONITOR_LIMITS_S = {"monitor_frozen_30s": 3.0, "monitor_frozen_limited_axis": 3.0,
                    "monitor_guardian_then_run_killed": 3.0, "monitor_foreign_rate_demand": 2.0,
                    "monitor_link_down_10s": 3.0}
SPEED = 1.0


def _say(line: str) -> None:
    print(line, flush=True)


def _ms(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.0f} ms"


def exit_rows(tmp: Path, seed: int) -> list[dict]:
    rows = []
    for name, path in exits.EXIT_PATHS.items():
        if path.virtual_only and SPEED is not None:
            rows.append({"path": name, "ok": True, "failed": [], "status": "-", "reason":
                         "virtual time only (tests/test_run_exits.py)", "to_safe_s": None,
                         "window_s": path.window_s})
            _say(f"exit {name:22s} virtual time only: tests/test_run_exits.py")
            continue
        r = exits.run_exit(name, tmp / f"exit_{name}", speed=SPEED, seed=seed)
        checks = exits.exit_checks(r)
        bad = exits.failed(checks)
        rows.append({"path": name, "ok": not bad, "failed": bad, "status": r.status,
                     "reason": r.reason, "to_safe_s": r.latency_s,
                     "window_s": exits.EXIT_PATHS[name].window_s})
        _say(f"exit {name:22s} {r.status:11s} safe after {_ms(r.latency_s):>8s}  "
             + ("ok" if not bad else f"FAILED {bad}"))
    return rows


def refused_rows(tmp: Path, seed: int) -> list[dict]:
    rows = []
    for name, mode in exits.REFUSED_STOPS.items():
        r = exits.run_refused_stop(mode, tmp / name, speed=SPEED, seed=seed)
        bad = exits.failed(exits.refused_checks(r))
        red = next((ln for ln in r.end_lines if ln.startswith("TABLE NOT CONFIRMED")), "")
        rows.append({"path": name, "ok": not bad, "failed": bad, "rc": r.rc, "console": red})
        _say(f"refused stop ({mode}): exit {r.rc}; {red[:90]}  " +
             ("ok" if not bad else f"FAILED {bad}"))
    return rows


def monitor_rows(tmp: Path, seed: int) -> list[dict]:
    from labkit.core.station import load_station

    rows = []
    for name, (kw, measured_from) in monitor.campaign_paths().items():
        station = load_station(str(kw["station"])) if kw.get("station") else default_station()
        plan = compile_plan(str(kw.get("procedure", monitor.YAW)), station)
        r = monitor.run_path(name, tmp / name, speed=SPEED, seed=seed, **kw)
        row = monitor.campaign_figure(name, r, plan.safe_stop_acl)
        limit = MONITOR_LIMITS_S.get(name)
        ok = r.rc in (1, 3) and "Traceback" not in r.console + r.stdout
        if limit is not None:
            ok = ok and row["to_safe_s"] is not None and row["to_safe_s"] <= limit
        if name == "monitor_frozen_limited_axis":
            seen = [r.guardian.get(k, {}).get("axes", {}).get("middle", {}).get("position_deg")
                    for k in ("table_last_read", "table_after")]
            row["middle_deg"] = seen
            ok = ok and None not in seen and max(seen) < 90.0
        if name == "monitor_limit_ignored":
            cmds = [ln for _, ln in monitor.commands(r.log)]
            i = cmds.index(":Limit 1,R,500,2") if ":Limit 1,R,500,2" in cmds else len(cmds)
            ok = ok and not any(ln.startswith(":Dem:Rate") for ln in cmds[i:])
        row.update(ok=bool(ok), measured_from=measured_from, limit_s=limit)
        rows.append(row)
        _say(f"{name:34s} exit {r.rc} {row['status']:9s} safe {_ms(row['to_safe_s']):>8s} after "
             f"{measured_from}  " + ("ok" if ok else f"FAILED ({r.reason[:80]})"))
    return rows


def disk_rows(tmp: Path, seed: int) -> list[dict]:
    """A tmpfs filled by another program: from the filling to the table safe and the session
    closed (at most disk.CLOSED_WITHIN_S). Without a tmpfs, a write limit: from the first
    failed write to the safe state (at most disk.DETECT_WINDOW_S)."""
    how = "tmpfs" if disk.tmpfs_unavailable(tmp) is None else "rlimit"
    r = disk.run_disk_full(tmp / "disk", how, seed=seed)
    tools = disk.tools_agree(r.session, tmp / "disk") if r.session else {}
    agree = (tools.get("repair_samples") == tools.get("info_samples")
             and tools.get("calibrate_rc") == 0)
    if how == "tmpfs":
        t = disk.fill_check(r, tools) if tools else {"known": False}
        to_safe, closed = t.get("stop_after_fill_s"), t.get("closed_after_fill_s")
        ok = (r.rc == 1 and t.get("found") and agree
              and max(to_safe or math.inf, closed or math.inf) <= disk.CLOSED_WITHIN_S)
        since = "the disk filling"
    else:
        end = tools.get("end", {})
        if end.get("write_failed_at_s") is None and "end.json" in r.sidecars:
            end = json.loads(r.sidecars["end.json"].read_text())
        t = disk.time_check(r, end, tools["repaired_copy"]) if tools else {"known": False}
        to_safe, closed = t.get("latency_s"), None
        ok = r.rc == 1 and t.get("found") and (to_safe or math.inf) <= disk.DETECT_WINDOW_S \
            and agree
        since = "the first failed write"
    row = {"path": f"disk_full ({how})", "ok": bool(ok), "to_safe_s": to_safe,
           "closed_s": closed, "measured_from": since,
           "samples_kept": tools.get("info_samples"), "status": tools.get("status"),
           "reason": tools.get("reason")}
    _say(f"disk full ({how}): safe {_ms(to_safe)}, closed {_ms(closed)} after {since}; "
         f"{row['samples_kept']} samples readable; {row['reason']}  {'ok' if ok else 'FAILED'}")
    return [row]


def kill_rows(tmp: Path, n: int, seed: int, workers: int) -> list[dict]:
    rng = random.Random(seed)
    seeds = [rng.randrange(1 << 20) for _ in range(n)]
    out: list[dict] = []
    lock = threading.Lock()
    todo = list(range(n))

    def work():
        while True:
            with lock:
                if not todo:
                    return
                k = todo.pop(0)
            r = crash.kill_trial(tmp / f"kill{k:02d}", random.Random(seeds[k]), seed=seeds[k],
                                 speed=SPEED)
            bad = [c for c, ok in crash.kill_checks(r, lost_max_s=1.0).items() if not ok]
            row = {"trial": k + 1, "ok": not bad, "failed": bad, "kill_to_stop_s": r.kill_to_stop_s,
                   "lost_s": r.lost_s, "confirmed": bool(r.guardian.get("confirmed")),
                   "counter_steps": r.counter_steps}
            with lock:
                out.append(row)
                _say(f"kill -9 #{k + 1:2d}: guardian stop {_ms(r.kill_to_stop_s)} after the kill, "
                     f"{r.status}, lost {_ms(r.lost_s)}  " + ("ok" if not bad else f"FAILED {bad}"))

    threads = [threading.Thread(target=work) for _ in range(max(1, workers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sorted(out, key=lambda r: r["trial"])


def bench_rows(tmp: Path, seed: int) -> list[dict]:
    env = {"LABKIT_LOCK_DIR": str(tmp / "locks")}
    rows = []
    with bench.Bench(tmp / "bench", seed=seed) as b:
        two = bench.two_runs(b, tmp / "two", env=env)
        plan = compile_plan(str(bench.HELD), default_station())
        sent = bench.second_run_sent(two.log, plan)
        ok = two.second_rc == 2 and two.first_rc == 1 and not sent and \
            f"pid {two.first_pid}" in two.second_stderr
        rows.append({"path": "two runs, one table", "ok": ok, "second_rc": two.second_rc,
                     "first_rc": two.first_rc, "second_sent": sent})
        _say(f"two runs: second exit {two.second_rc}, sent {sent or 'nothing'}; first exit "
             f"{two.first_rc}  {'ok' if ok else 'FAILED'}")
        st = bench.station_without_guardian(tmp / "no_guardian.yaml")
        live = bench.found_live(b, tmp / "live", st, env=env)
        mine = [ln for _, ln in live.log[live.log_at_kill:]]
        first_cmd = next((ln for ln in mine if "?" not in ln), "")
        ok = live.rc == 0 and "found live" in live.stdout and first_cmd == ":Mode:Off 1"
        rows.append({"path": "found live (no guardian, kill -9)", "ok": ok, "rc": live.rc,
                     "first_command": first_cmd})
        _say(f"found live: exit {live.rc}, first command {first_cmd!r}  {'ok' if ok else 'FAILED'}")
    return rows


def fuzz_rows(tmp: Path, n: int, seed: int) -> dict:
    from campaign.fuzz import fuzz_campaign

    from labkit.sim.serve import SimConfig, start_in_process

    with start_in_process(SimConfig(speed=1.0, seed=seed)) as b:
        fz = fuzz_campaign(n, b, tmp / "fuzz", seed=seed)
    bad = [r for r in fz if not r["rejected"]]
    for r in bad[:10]:
        _say(f"NOT REJECTED AS REQUIRED ({r['kind']}): {r['why']}: {r['message']}")
    out = {"inputs": len(fz), "rejected_clearly": len(fz) - len(bad),
           "bytes_sent_on_bad_input": sum(r["sent"] for r in fz)}
    _say(f"fuzz: {out['rejected_clearly']}/{out['inputs']} refused with file, line and field; "
         f"{out['bytes_sent_on_bad_input']} bytes reached an instrument")
    return out


def table(summary: dict) -> str:
    """The figures as docs/reliability.md shows them."""
    out = ["| exit path | ends as | event to safe state (x1, wall) | checks |", "|---|---|---|---|"]
    for r in summary.get("exits", []):
        out.append(f"| {r['path']} | {r['status']} | {_ms(r['to_safe_s'])} | "
                   f"{'pass' if r['ok'] else 'FAIL: ' + '; '.join(r['failed'])} |")
    for r in summary.get("monitor", []):
        limit = f" (at most {r['limit_s']:g} s)" if r.get("limit_s") else ""
        out.append(f"| {r['path']} | exit {r['rc']}, {r['status']} | {_ms(r['to_safe_s'])} from "
                   f"{r['measured_from']}{limit} | {'pass' if r['ok'] else 'FAIL: ' + r['reason']} |")
    for r in summary.get("disk", []):
        closed = f", closed {_ms(r['closed_s'])}" if r.get("closed_s") is not None else ""
        out.append(f"| {r['path']} | {r['status']} | safe {_ms(r['to_safe_s'])}{closed} after "
                   f"{r['measured_from']} | {'pass' if r['ok'] else 'FAIL'} |")
    k = summary.get("kills")
    if k:
        out.append(f"| kill -9 while turning, {k['trials']} trials (guardian) | unclosed | "
                   f"median {_ms(k['median_s'])}, worst {_ms(k['worst_s'])} | "
                   f"{k['passed']}/{k['trials']} pass |")
    for r in summary.get("refused", []):
        out.append(f"| {r['path']} | exit {r['rc']}, table not confirmed safe | - | "
                   f"{'pass' if r['ok'] else 'FAIL: ' + '; '.join(r['failed'])} |")
    for r in summary.get("bench", []):
        out.append(f"| {r['path']} | - | - | {'pass' if r['ok'] else 'FAIL'} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20, help="kill -9 trials (default 20)")
    p.add_argument("--fuzz", type=int, default=1000, help="fuzzed bad inputs (default 1000)")
    p.add_argument("--workers", type=int, default=2, help="kill trials run this many at a time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=",".join(PARTS), help=f"comma-separated: {', '.join(PARTS)}")
    a = p.parse_args(argv)
    parts = set(a.only.split(","))
    summary: dict = {"seed": a.seed, "speed": SPEED, "cpus": os.cpu_count(),
                     "load_1min_at_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="labkit-fault-campaign-") as tmp:
        tmp = Path(tmp)
        if "exits" in parts:
            summary["exits"] = exit_rows(tmp, a.seed + 11)
        if "refused" in parts:
            summary["refused"] = refused_rows(tmp, a.seed + 11)
        if "monitor" in parts:
            summary["monitor"] = monitor_rows(tmp, a.seed + 11)
        if "disk" in parts:
            summary["disk"] = disk_rows(tmp, a.seed + 8)
        if "kills" in parts and a.kills:
            rows = kill_rows(tmp, a.kills, a.seed, a.workers)
            times = [r["kill_to_stop_s"] for r in rows if r["kill_to_stop_s"] is not None]
            summary["kills"] = {"trials": len(rows), "passed": sum(r["ok"] for r in rows),
                                "median_s": statistics.median(times) if times else None,
                                "worst_s": max(times) if times else None,
                                "lost_worst_s": max((r["lost_s"] for r in rows
                                                     if r["lost_s"] is not None), default=None),
                                "rows": rows}
        if "bench" in parts:
            summary["bench"] = bench_rows(tmp, a.seed + 5)
        if "corruption" in parts:
            c = corruption_run(tmp / "corruption")
            summary["corruption"] = {k: c[k] for k in (
                "corrupt_byte_rate", "drop_byte_rate", "packets_sent", "packets_damaged",
                "damaged_accepted", "samples_invented", "intact_lost", "quality")}
            _say(f"corruption: {c['packets_damaged']} of {c['packets_sent']} packets damaged, "
                 f"{c['damaged_accepted']} accepted, {c['samples_invented']} invented, "
                 f"{c['intact_lost']} intact lost")
        if "fuzz" in parts and a.fuzz:
            summary["fuzz"] = fuzz_rows(tmp, a.fuzz, a.seed)
    summary["load_1min_at_end"] = os.getloadavg()[0]
    _say("")
    _say(table(summary))
    _say("")
    print(json.dumps(summary, sort_keys=True, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
