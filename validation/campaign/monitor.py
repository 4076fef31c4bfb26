"""The safety monitor's exit paths: what happens when the run itself fails, not the table — the
run frozen (SIGSTOP) or its guardian killed; the table doing what the plan did not ask (another
client's demand, a controller that ignores a limit or restarts); the link down for seconds; a
controller that refuses the stop for a while; one that serves a single connection.

Each is a `labkit run` subprocess against the simulators. What it left is read from the table
simulator's command log: the run's telemetry reads (`:Read:...;:Int? ...`) and the guardian's
own (the same with `;:Mode? ...` after it) tell the two apart, and a safe stop is the plan's
safe-stop lines followed by the mode and interlock read-back.
"""
from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from campaign.runs import (children, cmdline, PROCEDURES, LiveRun, clocks_of, end_lines, read_sim_log,
                           session_in, sim_logs_in)

RECORD_LINE = r"step \d+/\d+ \(line \d+\): record '"
YAW = PROCEDURES / "exit_yaw_6dps.yaml"
LIMITED = PROCEDURES / "exit_limited_turn.yaml"
LIMITED_STATION = PROCEDURES / "station_middle_limited.yaml"
RAMP = PROCEDURES / "ramp_2dps2.yaml"
SHORT = PROCEDURES / "exit_short.yaml"
STATIC = PROCEDURES / "exit_static.yaml"
TIGHT_STATION = PROCEDURES / "station_tight_limits.yaml"
# The requirements the checks hold a path to (docs/reliability.md, "The safety monitor"):
HEARTBEAT_GONE_S = 1.0        # a run (or a guardian) silent this long is gone ...
MONITOR_STOP_S = 1.0          # ... and the table is stopped within this of that
DEVIATION_STOP_S = 2.0        # from another client's command to the table safe
LINK_LOST_S = 0.5             # from a lost table link to the run's abort


@dataclass
class MonitorRun:
    name: str
    rc: int
    console: str
    stdout: str
    end_lines: list
    session: Path | None
    log: list = field(default_factory=list)          # (simulator t_s, line)
    guardian: dict = field(default_factory=dict)      # its sidecar, if it wrote one
    status: str = ""
    reason: str = ""
    events: list = field(default_factory=list)
    t_event_s: float | None = None                   # the harness's event, simulators' clock
    extra: dict = field(default_factory=dict)


def is_guardian_read(line: str) -> bool:
    return line.startswith(":Read:") and ":Mode?" in line


def is_run_read(line: str) -> bool:
    return line.startswith(":Read:") and ":Int?" in line and ":Mode?" not in line


def commands(log) -> list[tuple[float, str]]:
    return [(t, ln) for t, ln in log if "?" not in ln and "\t" not in ln]


def stopped_at(log, t_from: float, safe_lines) -> float | None:
    """The instant at which, after t_from, every safe-stop line had reached the controller (in
    any order: a run and its guardian may stop the table at the same instant, their lines
    interleaved), and the mode and interlock read-back followed (None: never)."""
    from labkit.instruments.acl_commands import query_axis_state

    want, seen, done = set(safe_lines), set(), None
    readback = query_axis_state([1, 2, 3])
    for t, ln in log:
        if t < t_from - 1e-9:
            continue
        if done is None and ln in want:
            seen.add(ln)
            if seen == want:
                done = t
        elif done is not None and ln == readback:
            return t
    return None


def safe_stop_indices(log, safe_lines) -> list[int]:
    """Where in the log the plan's safe-stop sequence began."""
    safe = list(safe_lines)
    lines = [ln for _, ln in log]
    return [i for i in range(len(log)) if lines[i:i + len(safe)] == safe]


def safe_stops(log, safe_lines) -> list[float]:
    """The instants at which the plan's safe-stop sequence began."""
    return [log[i][0] for i in safe_stop_indices(log, safe_lines)]




def guardian_of(run: LiveRun) -> int | None:
    for k in children(run.proc.pid):
        if "labkit.instruments.guardian" in cmdline(k):
            return k
    return None


def _kill_leftovers(pids) -> None:
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


def read_guardian(out: Path, wait_s: float = 20.0, final: bool = True) -> dict:
    """The guardian's record beside the session (waited for; `final`: its stop confirmed or
    given up, not a record of attempts still going on)."""
    deadline = time.monotonic() + wait_s
    doc: dict = {}
    while time.monotonic() < deadline:
        for p in (Path(out) / ".labkit").glob("*.guardian.json"):
            try:
                doc = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if doc.get("final") or not final:
                return doc
        time.sleep(0.05)
    return doc


def run_path(name: str, work: Path, *, procedure=YAW, faults=(), station=None, seed=11,
             action=None, speed=None, timeout_s: float = 240.0) -> MonitorRun:
    """One run; `action(run, guardian_pid)` (if any) is done once its record has begun."""
    from labkit.session.store import SessionStore

    out = Path(work) / "sessions"
    args = ["run", procedure, "--out", out, "--seed", seed, "--no-calibrate"]
    for f in faults:
        args += ["--sim-fault", f]
    if station is not None:
        args += ["--station", station]
    if speed is not None:
        args += ["--speed", speed]
    run = LiveRun(*args)
    kids: list = []
    extra: dict = {}
    try:
        if action is not None:
            run.wait_for(RECORD_LINE, timeout_s)
            kids = children(run.proc.pid)
            extra = action(run, guardian_of(run)) or {}
        rc = run.finish(timeout_s)
    finally:
        run.kill()
    res = MonitorRun(name, rc, run.stderr, run.stdout, end_lines(run.stdout), session_in(out),
                     extra=extra)
    logs = sim_logs_in(out)
    res.log = read_sim_log(logs[-1]) if logs else []
    # A guardian still stopping (exit 3) may take a while to write its final record; one the
    # harness killed writes none.
    killed = "guardian_pid" in extra
    res.guardian = read_guardian(out, wait_s=0.5 if killed else 20.0 if rc == 3 else 2.0)
    _kill_leftovers(k for k in kids if "labkit.instruments.guardian" in cmdline(k))
    if res.guardian.get("guardian_pid") and not res.guardian.get("final"):
        _kill_leftovers([int(res.guardian["guardian_pid"])])      # still trying: for ever
    if res.session is not None:
        s = SessionStore.open(res.session)
        res.status, res.reason = s.status, s.reason
        res.events = [(e.t_s, e.level, e.message) for e in s.events]
        res.extra["clocks"] = clocks_of(res.session)
    return res


def freeze(stop_wall_s: float):
    """SIGSTOP of the run for `stop_wall_s` of wall time, then SIGCONT."""
    def act(run, guardian):
        run.proc.send_signal(signal.SIGSTOP)
        time.sleep(stop_wall_s)
        run.proc.send_signal(signal.SIGCONT)
        return {}
    return act


def kill_guardian(then_run_after_s: float | None = None):
    def act(run, guardian):
        os.kill(guardian, signal.SIGKILL)
        if then_run_after_s is not None:
            time.sleep(then_run_after_s)
            run.proc.send_signal(signal.SIGKILL)
        return {"guardian_pid": guardian}
    return act


def last_run_read_before(log, index: int) -> float | None:
    """The instant of the run's last telemetry read before log line `index`."""
    hits = [t for t, ln in log[:index] if is_run_read(ln)]
    return hits[-1] if hits else None


def frozen_checks(r: MonitorRun, safe_lines) -> dict[str, bool]:
    """SIGSTOP of the run: its guardian stops the table on its own; the run, once it runs
    again, ends saying why and commands nothing but its own safe stop."""
    g = r.guardian
    at = safe_stop_indices(r.log, safe_lines)
    first = r.log[at[0]][0] if at else math.inf
    last = last_run_read_before(r.log, at[0]) if at else None
    after = [ln for t, ln in commands(r.log[at[0]:] if at else []) if ln not in safe_lines]
    return {
        "exit status 1": r.rc == 1,
        "no traceback": "Traceback" not in r.console + r.stdout,
        "guardian: its stop confirmed": bool(g.get("confirmed")),
        "guardian: the heartbeat named": "heartbeat stopped" in g.get("reason", ""),
        "the safe stop came while the run was frozen": last is not None and first > last
        and not any(is_run_read(ln) for t, ln in r.log[:at[0]] if t > last) if at else False,
        f"stopped within {HEARTBEAT_GONE_S + MONITOR_STOP_S:g} s of the run's last read":
            last is not None and first - last <= HEARTBEAT_GONE_S + MONITOR_STOP_S + 1e-6,
        "the run commanded nothing but stops after it": bool(at) and after == [],
        "session: aborted": r.status == "aborted",
        "session: the guardian's stop is the reason": "guardian" in r.reason
        and "stopped the table" in r.reason,
        "console: the status names the guardian": bool(r.end_lines)
        and "guardian" in r.end_lines[0],
    }


# ================================================================ the campaign at real time

def freeze_at_x1(stop_wall_s: float):
    """SIGSTOP for `stop_wall_s` (the harness's host instant of it kept, to place it on the
    simulators' clock), then SIGCONT."""
    def act(run, guardian):
        t = time.monotonic()
        run.proc.send_signal(signal.SIGSTOP)
        time.sleep(stop_wall_s)
        run.proc.send_signal(signal.SIGCONT)
        return {"t_event_mono": t}
    return act


def kill_guardian_then_run_at_x1(gap_s: float):
    def act(run, guardian):
        os.kill(guardian, signal.SIGKILL)
        time.sleep(gap_s)
        t = time.monotonic()
        run.proc.send_signal(signal.SIGKILL)
        return {"t_event_mono": t}
    return act


def campaign_paths(limited_station=LIMITED_STATION) -> dict:
    """name -> (run_path keywords, what the figure is measured from) at real time; instants of
    the simulators' clock leave the run some seconds to start on a busy machine."""
    return {
        "monitor_frozen_30s": (dict(action=freeze_at_x1(30.0)), "the SIGSTOP"),
        "monitor_frozen_limited_axis": (dict(procedure=LIMITED, station=limited_station,
                                             faults=("position_limits=unenforced",),
                                             action=freeze_at_x1(30.0)), "the SIGSTOP"),
        "monitor_guardian_then_run_killed": (dict(action=kill_guardian_then_run_at_x1(3.0)),
                                             "the run's death"),
        "monitor_foreign_rate_demand": (dict(faults=("foreign_command=:Dem:Rate 1,100",
                                                     "foreign_command_at_s=25")),
                                        "the other client's command"),
        "monitor_restart": (dict(station=TIGHT_STATION, faults=("restart_at_s=25",
                                                                "restart_s=2")),
                            "the restart"),
        "monitor_limit_ignored": (dict(procedure=RAMP, faults=(r"ignore_command=:Limit 1,R,500,2$",)),
                                  "-"),
        "monitor_link_down_10s": (dict(faults=("link_down_at_s=25", "link_down_s=10")),
                                  "the link's return"),
    }


def campaign_figure(name: str, r: MonitorRun, safe_lines) -> dict:
    """The time to the safe state, from the path's event, on the simulators' clock (x1)."""
    clocks = r.extra.get("clocks")
    stops = safe_stops(r.log, safe_lines)
    t_event = None
    if "t_event_mono" in r.extra and clocks is not None and clocks.t0_mono_s is not None:
        t_event = clocks.from_monotonic(r.extra["t_event_mono"])
    elif name == "monitor_foreign_rate_demand":
        t_event = 25.0
    elif name == "monitor_restart":
        t_event = 25.0
    elif name == "monitor_link_down_10s":
        t_event = 35.0
    after = [t for t in stops if t_event is None or t >= t_event - 1e-6]
    first = after[0] if after else None
    if name == "monitor_guardian_then_run_killed":
        first = stops[0] if stops else None        # the run's own, before its death
    to_safe = None if first is None or t_event is None else first - t_event
    return {"path": name, "rc": r.rc, "status": r.status or "-", "reason": r.reason,
            "to_safe_s": to_safe, "guardian_confirmed": bool(r.guardian.get("confirmed"))}
