"""Simulators started on their own, outside any run, and runs that reach them by address as they
would reach a bench's instruments (`--imu PTY --table RESOURCE`): two runs against one table,
and a table left turning by a killed run that had no guardian.

The simulators are the same process `labkit run` starts for itself (labkit.sim.serve) at x1 (a
run against addresses runs on the wall clock), with the table's command log kept in a file.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from campaign.runs import children, cmdline, PROCEDURES, ROOT, LiveRun, labkit_env, read_sim_log, session_in

SHORT = PROCEDURES / "exit_short.yaml"
HELD = PROCEDURES / "exit_held.yaml"          # a long record, ended by Ctrl-C once the second
                                              # run has come and gone, however slow a machine
YAW = PROCEDURES / "exit_yaw_6dps.yaml"
RECORD_LINE = r"step \d+/\d+ \(line \d+\): record '"


class Bench:
    """The simulators as a child process; `stop()` (or leaving the `with`) ends them."""

    def __init__(self, work: Path, seed: int = 5):
        from labkit.core.jsonconv import to_jsonable
        from labkit.sim.serve import SimConfig

        work = Path(work)
        work.mkdir(parents=True, exist_ok=True)
        self.log_path = work / "sim-table.log"
        cfg = SimConfig(speed=1.0, seed=seed, table_log_path=str(self.log_path))
        self.proc = subprocess.Popen([sys.executable, "-m", "labkit.sim.serve", "--json",
                                      json.dumps(to_jsonable(cfg))], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                     env=labkit_env(), start_new_session=True)
        info = json.loads(self.proc.stdout.readline())
        self.imu_port, self.table_resource = info["imu_port"], info["table_resource"]
        self.t0_mono_s = info["clock"]["t0_mono_s"]

    def log(self) -> list[tuple[float, str]]:
        return read_sim_log(self.log_path)

    def now_s(self) -> float:
        return time.monotonic() - self.t0_mono_s

    def args(self) -> list[str]:
        return ["--imu", self.imu_port, "--table", self.table_resource]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def second_run_sent(log, plan) -> list[str]:
    """What in a log from the first run's start the first run (and its guardian) did not send:
    its command lines are its plan's up to its record, then its safe stop (Ctrl-C ended it
    there); it identifies the table twice (itself and its guardian) and asks its axes twice
    (once to prove its link outlived the guardian's connection, once before its start lines);
    anything beyond that came from the second run."""
    lines = [ln for _, ln in log]
    extra = []
    commands = [ln for ln in lines if "?" not in ln and "\t" not in ln]
    before_record = list(plan.start_acl) + [c for s in plan.steps[:[s.kind for s in plan.steps]
                                                                   .index("record")] for c in s.acl]
    if commands != before_record + list(plan.safe_stop_acl):
        extra += [f"commands differ from the first run's plan: {len(commands)} lines"]
    for line, n in (("*IDN?", 2), (":Query:System?", 2)):
        if lines.count(line) != n:
            extra.append(f"{line} x{lines.count(line)}")
    return extra


@dataclass
class TwoRuns:
    first_rc: int
    first_stdout: str
    first_session: Path | None
    second_rc: int
    second_stderr: str
    first_pid: int
    log: list = field(default_factory=list)                # from the first run's start


def alias(resource: str) -> str:
    """The same controller written another way: the host by name, no board number, the class
    in lower case (`TCPIP0::127.0.0.1::P::SOCKET` -> `TCPIP::localhost::P::socket`)."""
    head, host, port, cls = resource.split("::")
    return f"TCPIP::{'localhost' if host == '127.0.0.1' else host}::{port}::{cls.lower()}"


def two_runs(bench: Bench, work: Path, env: dict | None = None,
             second_by_alias: bool = False) -> TwoRuns:
    """A second run started while the first records against the same table (`second_by_alias`:
    the second reaches it by another name, with an IMU of its own, the built-in simulator, so
    that only the table's lock can refuse it)."""
    work = Path(work)
    n_start = len(bench.log())
    first = LiveRun("run", HELD, *bench.args(), "--out", work / "first", "--no-calibrate",
                    env=env)
    second_args = (["--imu", "sim", "--table", alias(bench.table_resource)]
                   if second_by_alias else bench.args())
    try:
        first.wait_for(RECORD_LINE, 120)
        second = LiveRun("run", SHORT, *second_args, "--out", work / "second", "--no-calibrate",
                         env=env)
        second_rc = second.finish(120)
        # The first run records a second more whatever the second took to be refused (a quick
        # refusal would leave a record too short to show it whole).
        time.sleep(1.0)
        first.send(signal.SIGINT)
        first_rc = first.finish(120)
    finally:
        first.kill()
    return TwoRuns(first_rc, first.stdout, session_in(work / "first"), second_rc, second.stderr,
                   first.proc.pid, bench.log()[n_start:])


@dataclass
class FoundLive:
    killed_session: Path | None
    t_kill_s: float
    log_at_kill: int
    rc: int
    stdout: str
    session: Path | None
    log: list = field(default_factory=list)


def found_live(bench: Bench, work: Path, station: Path, env: dict | None = None) -> FoundLive:
    """A run with no guardian killed while the outer axis turns, then the next run."""
    work = Path(work)
    killed = LiveRun("run", YAW, "--station", station, *bench.args(), "--out", work / "killed",
                     "--no-calibrate", env=env)
    try:
        killed.wait_for(RECORD_LINE, 120)
        time.sleep(1.0)
        t_kill = bench.now_s()
        killed.proc.send_signal(signal.SIGKILL)
        killed.finish(30)
    finally:
        killed.kill()
    time.sleep(0.5)                         # nobody stops the table: it goes on turning
    n_at_kill = len(bench.log())
    nxt = LiveRun("run", SHORT, *bench.args(), "--out", work / "next", "--no-calibrate", env=env)
    try:
        rc = nxt.finish(180)
    finally:
        nxt.kill()
    return FoundLive(session_in(work / "killed"), t_kill, n_at_kill, rc, nxt.stdout,
                     session_in(work / "next"), bench.log())


def station_without_guardian(path: Path) -> Path:
    """The built-in station with `table.guardian: none`."""
    from importlib import resources

    text = resources.files("labkit").joinpath("data", "default_station.yaml").read_text("utf-8")
    text = text.replace("  tcp_length_byteorder: little\n",
                        "  tcp_length_byteorder: little\n  guardian: none\n", 1)
    assert "guardian: none" in text
    path.write_text(text, encoding="utf-8")
    return path


@dataclass
class BothKilled:
    log_at_kill: int
    check_rc: int
    check_out: str
    stop_rc: int
    stop_out: str
    after_rc: int
    after_out: str
    log: list = field(default_factory=list)


def station_for(bench: Bench, path: Path) -> Path:
    """A station file whose instruments are these simulators, reached by address."""
    from importlib import resources

    text = resources.files("labkit").joinpath("data", "default_station.yaml").read_text("utf-8")
    text = text.replace("  port: sim ", f"  port: {bench.imu_port} ", 1)
    text = text.replace("  resource: sim ", f"  resource: {bench.table_resource} ", 1)
    assert bench.table_resource in text and bench.imu_port in text
    path.write_text(text, encoding="utf-8")
    return path


def both_killed(bench: Bench, work: Path, env: dict | None = None) -> BothKilled:
    """kill -9 of a run and its guardian together while the outer axis turns (an OOM kill or
    a cgroup kill of the login session): then `labkit station check`, `labkit stop`, and
    `labkit station check` again."""
    from campaign.runs import run_labkit

    work = Path(work)
    run = LiveRun("run", YAW, *bench.args(), "--out", work / "killed", "--no-calibrate", env=env)
    try:
        run.wait_for(RECORD_LINE, 120)
        time.sleep(1.0)
        kids = [k for k in children(run.proc.pid) if "guardian" in cmdline(k)]
        run.proc.send_signal(signal.SIGKILL)
        for k in kids:
            os.kill(k, signal.SIGKILL)
        run.finish(30)
    finally:
        run.kill()
    time.sleep(0.5)
    n_at_kill = len(bench.log())
    station = station_for(bench, work / "station.yaml")
    check = run_labkit("station", "check", station, env=env)
    stop = run_labkit("stop", "--station", station, env=env)
    after = run_labkit("station", "check", station, env=env)
    return BothKilled(n_at_kill, check.returncode, check.stdout + check.stderr, stop.returncode,
                      stop.stdout + stop.stderr, after.returncode, after.stdout + after.stderr,
                      bench.log())


