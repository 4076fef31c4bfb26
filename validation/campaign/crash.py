"""kill -9 of `labkit run` while the table turns: the guardian, a process of its own with its own
connection to the controller, stops the table; the session the run leaves is readable.

The time from the kill to the safe stop is measured on the simulators' clock at x1 (the kill's
host instant placed on it through the session's clock origin). In virtual time the simulated
clock stops with the run (its only participant), so the guardian's lines carry the instant of
the kill and only their order tells.
"""
from __future__ import annotations

import random
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from campaign.exits import safe_stop_after
from campaign.runs import (children, PROCEDURES, LiveRun, clocks_of, read_sim_log, run_labkit, session_in,
                           sim_log_of)

PROCEDURE = PROCEDURES / "exit_yaw_6dps.yaml"
RECORD_LINE = r"step \d+/\d+ \(line \d+\): record 'yaw_rate_6dps'"
GUARDIAN_WAIT_S = 20.0
# The IMU is polled at 20 Hz from a 7372.8 Hz counter: 368.64 ticks between samples.
POLL_TICKS = 7372.8 / 20.0



def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@dataclass
class KillTrial:
    seed: int
    speed: float | None
    delay_s: float                       # wall seconds after the record's first line
    session: Path | None = None
    status: str = ""
    guardian: dict = field(default_factory=dict)
    stop: dict = field(default_factory=dict)
    t_kill_s: float | None = None        # on the simulators' clock (x1 only)
    kill_to_stop_s: float | None = None  # x1 only: kill to the first safe-stop line
    rate_at_kill_dps: float | None = None
    run_stopped_table: bool = False      # a safe stop of the run's own before the guardian's
    info: str = ""
    readable: bool = False
    counter_steps: list = field(default_factory=list)
    lost_s: float | None = None          # the last sample on disk before the kill
    simulators_exited: bool = False
    why: str = ""


def kill_trial(work: Path, rng: random.Random, *, seed: int = 1, speed: float | None = None,
               guardian_wait_s: float = GUARDIAN_WAIT_S) -> KillTrial:
    from labkit.core.station import default_station
    from labkit.procedure.plan import compile_plan
    from labkit.session.store import SessionStore, sidecar_path

    work = Path(work)
    out = work / "sessions"
    args = ["run", PROCEDURE, "--out", out, "--seed", seed, "--no-calibrate"]
    if speed is not None:
        args += ["--speed", speed]
    delay = rng.uniform(0.2, 1.0) if speed is None else rng.uniform(0.5, 3.0)
    res = KillTrial(seed, speed, round(delay, 3))
    run = LiveRun(*args)
    try:
        run.wait_for(RECORD_LINE, 180)
        time.sleep(delay)
        kids = children(run.proc.pid)
        t_kill = time.monotonic()
        run.proc.send_signal(signal.SIGKILL)
        run.finish(30)
    finally:
        run.kill()
    res.session = session_in(out)
    if res.session is None:
        res.why = "no session file"
        return res
    side = sidecar_path(res.session, "guardian")
    deadline = time.monotonic() + guardian_wait_s
    while not side.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    end = time.monotonic() + 10
    while any(_alive(k) for k in kids) and time.monotonic() < end:
        time.sleep(0.05)
    res.simulators_exited = not any(_alive(k) for k in kids)
    try:
        import json
        res.guardian = json.loads(side.read_text()) if side.exists() else {}
        s = SessionStore.open(res.session)
    except Exception as e:  # noqa: BLE001 - whether it opens is the figure
        res.why = f"{type(e).__name__}: {e}"
        return res
    res.status = s.status
    log = read_sim_log(sim_log_of(res.session))
    plan = compile_plan(str(PROCEDURE), default_station())
    safe = list(plan.safe_stop_acl)
    starts = [i for i in range(len(log)) if [ln for _, ln in log[i:i + len(safe)]] == safe]
    # the plan's stop lines occur once, the guardian's; the run never got to send its own
    res.run_stopped_table = len(starts) > 1
    clocks = clocks_of(res.session)
    if speed is not None and clocks.t0_mono_s is not None:
        res.t_kill_s = clocks.from_monotonic(t_kill)
        res.stop = safe_stop_after(log, res.t_kill_s, safe)
        if res.stop.get("found"):
            res.kill_to_stop_s = res.stop["t_first_stop_line_s"] - res.t_kill_s
    elif starts:
        t_frozen = log[starts[-1]][0]      # virtual time stopped with the run: the kill instant
        res.t_kill_s = t_frozen
        res.stop = safe_stop_after(log, t_frozen, safe)
    tel = s.telemetry
    if len(tel):
        res.rate_at_kill_dps = float(tel.rate_dps[-1, 0])
    imu = s.imu
    rec = [g for g in s.segments if g.label == "yaw_rate_6dps"]
    if rec and len(imu):
        inside = imu.t_s >= rec[0].t_start_s
        res.counter_steps = sorted(set(np.round(np.diff(imu.counter_ext[inside].astype(float))
                                                / POLL_TICKS).astype(int).tolist()))
        if res.t_kill_s is not None:
            res.lost_s = res.t_kill_s - clocks.from_session(float(imu.t_s[-1]))
    info = run_labkit("info", res.session, timeout_s=120)
    res.info = info.stdout + info.stderr
    res.readable = info.returncode == 0 and "unclosed" in info.stdout
    return res


def kill_checks(r: KillTrial, lost_max_s: float) -> dict[str, bool]:
    return {
        "a session": r.session is not None and not r.why,
        "status unclosed": r.status == "unclosed",
        "the table was turning at the kill": r.rate_at_kill_dps is not None
        and abs(r.rate_at_kill_dps - 6.0) < 0.01,
        "guardian sidecar: confirmed": bool(r.guardian.get("confirmed")),
        "safe-stop lines after the kill": bool(r.stop.get("found")),
        # after the read-back the guardian reads the table once more for its record: queries
        # only, never a command
        "then the read-back, nothing commanded after": bool(r.stop.get("readback"))
        and all("?" in ln for ln in r.stop.get("after", ["x"])),
        "no command between the kill and the stop": r.stop.get("commands_between") == [],
        "the run itself sent no stop": not r.run_stopped_table,
        "labkit info reads it, says unclosed": r.readable,
        "labkit info shows the guardian's record": "guardian" in r.info
        and "table safe: all axes off, interlocks open" in r.info,
        # in virtual time the polls keep their cadence exactly; on the wall clock a busy host
        # polls late (a step of two periods) or twice (none), which is its delay, not a loss
        "record continuous (one poll per sample)": r.speed is not None
        or set(r.counter_steps) == {1},
        f"at most {lost_max_s:g} s lost": r.lost_s is not None and r.lost_s <= lost_max_s,
        "simulators exited after the guardian": r.simulators_exited,
    }
