"""Every way a `labkit run` ends early, one subprocess run each against the simulators, and what
must hold afterwards: the table's safe-stop lines at the simulator after the event (nothing that
moves it in between, only the read-back after), the session's status and reason, the console's
end lines, the data recorded up to the event.

The event's instant on the simulators' clock: a fault's scheduled time; a signal's, from the
session's `stop requested` event (virtual time) or the instant the harness sent it (wall clock);
a refused command's, from the simulator's log; an injected defect's, from its own event.
"""
from __future__ import annotations

import math
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from campaign.runs import (PROCEDURES, LiveRun, clocks_of, end_lines, read_sim_log, session_in,
                           sim_log_of, sim_logs_in)

SAFE_WINDOW_S = 0.5          # from the event to the safe state read back
WAIT_WINDOW_S = 0.2          # the first Ctrl-C during a long wait
# A fault's instant on the simulators' clock. Virtual time: the record starts at 1 s (the run's
# start-up takes no simulated time). At x1 the start-up (three interpreters, the IMU and table
# identified) passes on the simulators' clock too, a few seconds on a loaded machine. Each
# path's fault lands at its own fraction of a second past this (fault_at_s): wherever it falls
# on the telemetry's read grid, the bound must hold.
FAULT_AT_S = {None: 5.0, 1.0: 15.0}


def fault_at_s(name: str, speed: float | None) -> float:
    """The fault's instant for one path: the base instant plus a fraction of a second drawn
    from the path's name (the same for every run of it)."""
    import zlib

    return round(FAULT_AT_S[speed] + (zlib.crc32(name.encode()) % 1000) / 1000.0, 3)
SIGNAL_DELAY_S = {None: 0.3, 1.0: 2.0}     # wall seconds after the record's first line
TWICE_GAP_S = 0.25           # wall seconds from a first Ctrl-C to the second
RECORD_LINE = r"step \d+/\d+ \(line \d+\): record 'static'"
COUNTER_HZ = 7372.8           # the simulated unit's counter (its tick is fitted, not assumed)
IMU_NATIVE_HZ = 133.0         # continuous mode; below it the unit is polled

# A defect inside a step, injected into labkit itself (a subprocess of this wrapper): the record
# step raises a ZeroDivisionError 2 s into its data, as a bug would.
BUG_WRAPPER = """
import sys
import labkit.procedure.engine as engine
def _record(self, step):
    self._sleep(2.0, step)
    self.event("injected: a defect inside the record step", "warning")
    raise ZeroDivisionError("injected: a defect inside the record step")
engine.Engine._record = _record
from labkit.cli import entry
entry()
"""


def signal_slip_s(path: "ExitPath", speed: float | None) -> float:
    """How much later than its stamp a signal can be acted on in virtual time: a signal comes
    at a wall-clock instant, and the clock can take one step between the handler and the
    engine. During a static record a step is one telemetry read at the hold rate; elsewhere the
    0.1 s the windows already allow for. On wall clocks (the campaign at x1): nothing."""
    if speed is not None or path.trigger not in ("signal", "hangup") or not path.in_record:
        return 0.0
    from labkit.procedure.runner import TELEMETRY_HOLD_HZ_VIRTUAL

    return 1.0 / TELEMETRY_HOLD_HZ_VIRTUAL


@dataclass(frozen=True)
class ExitPath:
    name: str
    trigger: str                     # signal | hangup | fault | bug | refused
    status: str                      # the session's end status
    reason: str                      # a part of the recorded reason
    signals: tuple = ()
    faults: tuple = ()               # --sim-fault items; {t} is the fault's instant
    procedure: str = "exit_static.yaml"
    window_s: float = SAFE_WINDOW_S
    exit_code: int = 1
    in_record: bool = True           # the event lands in the 'static' record
    speed: float | None = None       # the path's own speed, whatever the campaign's
    event_signal: int = 0            # the signal whose instant is the event
    # Its event is placed by the plan's own timing (a 0.1 s window of the procedure): only the
    # simulators' clock in virtual time puts it there; at real time the run's start-up moves it.
    virtual_only: bool = False


EXIT_PATHS = {p.name: p for p in (
    ExitPath("sigint_once", "signal", "interrupted", "operator interrupt (Ctrl-C)",
             signals=(signal.SIGINT,)),
    # At real time, the second Ctrl-C TWICE_GAP_S after the first, while the record waits for
    # its last sample (a unit polled at 0.2 Hz: the full SEGMENT_TAIL_S): safe within the window
    # of the second only if it cut that wait. (In virtual time the wait passes in no wall time.)
    ExitPath("sigint_twice", "signal", "interrupted", "Ctrl-C) twice: straight to the safe state",
             signals=(signal.SIGINT, signal.SIGINT), procedure="exit_polled_slow.yaml",
             speed=1.0, event_signal=1),
    ExitPath("sigint_in_wait", "signal", "interrupted", "operator interrupt (Ctrl-C)",
             signals=(signal.SIGINT,), procedure="exit_wait.yaml", window_s=WAIT_WINDOW_S,
             in_record=False),
    ExitPath("sigterm", "signal", "interrupted", "SIGTERM", signals=(signal.SIGTERM,)),
    ExitPath("sighup", "hangup", "interrupted", "SIGHUP: the controlling terminal closed"),
    ExitPath("sigquit", "signal", "interrupted", "SIGQUIT", signals=(signal.SIGQUIT,)),
    ExitPath("step_refused", "refused", "aborted", "command refused (injected fault)",
             faults=("reject_command=:Dem:Rate 1",), procedure="exit_turn.yaml", in_record=False),
    ExitPath("step_bug", "bug", "failed", "internal error: ZeroDivisionError"),
    ExitPath("imu_silent", "fault", "aborted", "IMU link lost", faults=("link_loss_at_s={t}",)),
    ExitPath("imu_silent_polled", "fault", "aborted", "IMU link lost",
             faults=("link_loss_at_s={t}",), procedure="exit_polled.yaml"),
    # A unit polled slowly is heard to be silent only at the first poll it does not answer:
    # up to one poll period (0.5 s) + the 0.25 s link timeout + one clock step (0.1 s).
    ExitPath("imu_silent_polled_2hz", "fault", "aborted", "IMU link lost",
             faults=("link_loss_at_s={t}",), procedure="exit_polled_2hz.yaml",
             window_s=0.5 + 0.25 + 0.1),
    ExitPath("imu_port_closed", "fault", "aborted", "IMU link lost",
             faults=("close_port_at_s={t}",)),
    ExitPath("interlock_fault", "fault", "aborted", "table middle axis interlock fault",
             faults=("interlock_fault_at_s={t}", "axis=middle")),
    ExitPath("velocity_trip", "fault", "aborted", "table inner axis interlock fault",
             faults=("velocity_trip_at_s={t}", "axis=inner")),
    # The same fault while the table turns (its 'turning' record): telemetry there reads at its
    # full rate, in virtual time too.
    ExitPath("interlock_fault_turning", "fault", "aborted", "table outer axis interlock fault",
             faults=("interlock_fault_at_s={t}", "axis=outer"), procedure="exit_turn.yaml",
             in_record=False, virtual_only=True),
    # A fault while the record waits seconds for each sample of a slowly polled unit: the
    # safe stop does not wait for the sample that may still come.
    # (At 0.2 Hz a few seconds of record hold a sample or two: the record's own checks are the
    # other paths'.)
    ExitPath("interlock_fault_polled_slow", "fault", "aborted",
             "table middle axis interlock fault",
             faults=("interlock_fault_at_s={t}", "axis=middle"), procedure="exit_polled_slow.yaml",
             in_record=False),
)}

# The controller refuses the stop: not an exit path of its own but what any of them meets.
REFUSED_STOPS = {"refuse_interlock": "interlock", "refuse_both": "both"}


@dataclass
class ExitResult:
    name: str
    rc: int
    console: str
    stdout: str
    end_lines: list
    session: Path | None
    speed: float | None
    status: str = ""
    reason: str = ""
    end: dict = field(default_factory=dict)
    events: list = field(default_factory=list)      # (t_s, level, message), session time
    log: list = field(default_factory=list)          # (simulator t_s, line)
    t_event_s: float | None = None                   # simulators' clock
    stop: dict = field(default_factory=dict)         # safe_stop_after() of the log
    record: dict = field(default_factory=dict)       # the data up to the event
    plan: object = None

    @property
    def latency_s(self) -> float:
        return self.stop.get("latency_s", math.inf)


def sim_faults(path: ExitPath, speed: float | None) -> list[str]:
    out = []
    for item in path.faults:
        out += ["--sim-fault", item.format(t=f"{fault_at_s(path.name, speed):g}")]
    return out


def run_exit(name: str, work: Path, *, speed: float | None = None, seed: int = 11,
             timeout_s: float = 240.0) -> ExitResult:
    """One exit path: the run, then everything it left, checked by `exit_checks`."""
    path = EXIT_PATHS[name]
    speed = path.speed if path.speed is not None else speed
    work = Path(work)
    out = work / "sessions"
    args = ["run", PROCEDURES / path.procedure, "--out", out, "--seed", seed, "--no-calibrate",
            *sim_faults(path, speed)]
    if speed is not None:
        args += ["--speed", speed]
    if path.trigger == "bug":
        run = LiveRun("-c", BUG_WRAPPER, *args, python=True)
    else:
        run = LiveRun(*args, pty=path.trigger == "hangup")
    try:
        if path.trigger in ("signal", "hangup"):
            pattern = r"wait 3600 s" if path.procedure == "exit_wait.yaml" else RECORD_LINE
            run.wait_for(pattern, timeout_s)
            time.sleep(SIGNAL_DELAY_S[speed])
            if path.trigger == "hangup":
                run.hang_up()
            for k, sig in enumerate(path.signals):
                if k:
                    time.sleep(TWICE_GAP_S)
                run.send(sig)
        rc = run.finish(timeout_s)
    finally:
        run.kill()
    return collect(name, run, rc, out, speed)


def collect(name: str, run: LiveRun, rc: int, out: Path, speed: float | None) -> ExitResult:
    from labkit.core.station import default_station
    from labkit.procedure.plan import compile_plan
    from labkit.session.store import SessionStore

    path = EXIT_PATHS.get(name)
    session = session_in(out)
    res = ExitResult(name, rc, run.stderr, run.stdout, end_lines(run.stdout), session, speed)
    if path is not None:
        res.plan = compile_plan(str(PROCEDURES / path.procedure), default_station())
    if session is None:
        logs = sim_logs_in(out)
        res.log = read_sim_log(logs[-1]) if logs else []
        return res
    s = SessionStore.open(session)
    res.status, res.reason, res.end = s.status, s.reason, s.end
    res.events = [(e.t_s, e.level, e.message) for e in s.events]
    res.log = read_sim_log(sim_log_of(session))
    if path is None:
        return res
    clocks = clocks_of(session)
    res.t_event_s = event_time(path, res, run, clocks)
    if res.t_event_s is not None:
        skip = path.faults[0].split("=", 1)[1] if path.trigger == "refused" else None
        res.stop = safe_stop_after(res.log, res.t_event_s, res.plan.safe_stop_acl, skip)
        res.record = record_before(s, res.t_event_s - clocks.t0_s, res.plan.imu_rate_hz)
    return res


def event_time(path: ExitPath, res: ExitResult, run: LiveRun, clocks) -> float | None:
    """The event's instant on the simulators' clock (None: not found, a failed check)."""
    if path.trigger == "fault":
        return fault_at_s(path.name, res.speed)
    if path.trigger in ("signal", "hangup") and res.speed is not None:
        sent = run.t_hangup_mono if path.trigger == "hangup" else \
            run.t_signal_mono[path.event_signal]
        return clocks.from_monotonic(sent)
    if path.trigger == "refused":
        head = path.faults[0].split("=", 1)[1].lower().replace(" ", "")
        hits = [t for t, line in res.log if line.lower().replace(" ", "").startswith(head)]
        return hits[0] if hits else None
    word = "stop requested" if path.trigger in ("signal", "hangup") else "injected: "
    hits = [t for t, _, m in res.events if m.startswith(word)]
    return clocks.from_session(hits[0]) if hits else None


LOG_RESOLUTION_S = 1e-6         # the table simulator's command log: seconds to six decimals


def safe_stop_after(log, t_event_s: float, safe_lines, event_line: str | None = None) -> dict:
    """Where the safe stop begins after the event, whether the exact plan lines follow, then the
    read-back of mode and interlocks, then nothing; and any command sent in between (but the
    event itself: a line starting with `event_line`, refused by the controller)."""
    from labkit.instruments.acl_commands import query_axis_state

    safe = list(safe_lines)
    readback = query_axis_state([1, 2, 3])
    lines = [line for _, line in log]
    # the simulator's log keeps microseconds: a line at the event's own instant may read as
    # up to half a microsecond before it
    t_from = t_event_s - LOG_RESOLUTION_S
    start = next((i for i, (t, line) in enumerate(log) if t >= t_from
                  and lines[i:i + len(safe)] == safe), None)
    if start is None:
        return {"found": False, "latency_s": math.inf, "commands_between": [], "after": []}
    first_after = next((i for i, (t, _) in enumerate(log) if t >= t_from), start)
    between = [f"{t:.3f} {line}" for t, line in log[first_after:start] if "?" not in line]
    if event_line is not None:
        key = event_line.lower().replace(" ", "")
        between = [b for b in between if not b.split(" ", 1)[1].lower().replace(" ", "")
                   .startswith(key)]
    end = start + len(safe)
    t_read = log[end][0] if end < len(log) and lines[end] == readback else math.inf
    return {"found": True, "latency_s": t_read - t_event_s,
            "t_first_stop_line_s": log[start][0], "readback": end < len(log) and
            lines[end] == readback, "commands_between": between,
            "after": [f"{t:.3f} {line}" for t, line in log[end + 1:]]}


def record_before(s, t_event_session_s: float, rate_hz: float) -> dict:
    """The 'static' record up to the event: it started before it, its samples are continuous
    (every counter step one sample) and cover it up to the event. Its start is the step's own
    event (a record that raised has no segment)."""
    starts = [e.t_s for e in s.events if re.match(r"step \d+/\d+ \(line \d+\): record 'static'",
                                                  e.message)]
    if not starts:
        return {"in_record": False}
    t0 = starts[0]
    seg = [g for g in s.segments if g.label == "static"]
    imu = s.imu
    inside = (imu.t_s >= t0) & (imu.t_s <= t_event_session_s)
    steps = np.diff(imu.counter_ext[inside].astype(np.int64)) if imu.counter_ext is not None \
        else np.diff(imu.counter[inside].astype(np.int64)) % 65536
    # in sample periods: the unit's counter ticks at 7372.8 Hz
    steps = np.round(steps / (COUNTER_HZ / rate_hz)).astype(int)
    t_last = float(imu.t_s[inside].max()) if inside.any() else t0
    return {"in_record": t0 < t_event_session_s, "t_start_s": t0,
            "t_end_s": seg[0].t_end_s if seg else None, "samples": int(inside.sum()),
            "expected": (t_event_session_s - t0) * rate_hz, "rate_hz": rate_hz,
            "counter_steps": sorted(set(steps.tolist())),
            "missing_before_event_s": t_event_session_s - t_last}


def exit_checks(res: ExitResult) -> dict[str, bool]:
    """Name -> passed, for one exit path."""
    path = EXIT_PATHS[res.name]
    c = {"exit status {path.exit_code}".format(path=path): res.rc == path.exit_code,
         "no traceback": "Traceback" not in res.console + res.stdout,
         "a session": res.session is not None}
    if res.session is None:
        return c
    c[f"status {path.status}"] = res.status == path.status
    c[f"reason names {path.reason!r}"] = path.reason.lower() in res.reason.lower()
    c["safe stop confirmed in the session"] = bool((res.end.get("safe_stop") or {})
                                                   .get("confirmed"))
    c["end event"] = any(m.startswith("end: ") for _, _, m in res.events)
    c["the event's instant known"] = res.t_event_s is not None
    st = res.stop
    c["safe-stop lines after the event"] = bool(st.get("found"))
    c["then the read-back"] = bool(st.get("readback"))
    c["nothing after the read-back"] = st.get("after") == []
    c["no command between the event and the stop"] = st.get("commands_between") == []
    window = path.window_s + signal_slip_s(path, res.speed)
    c[f"safe within {window:g} s"] = res.latency_s <= window
    if path.trigger != "hangup":       # a closed terminal shows nothing
        e = res.end_lines
        c["console: status first"] = bool(e) and e[0].startswith(f"status: {path.status} (")
        c["console: table safe"] = len(e) > 1 and \
            e[1] == "table safe: all axes off, interlocks open (read back)"
        c["console: data quality"] = len(e) > 2 and e[2].startswith("data quality: ")
        c["console: session path last"] = bool(e) and e[-1] == str(res.session)
    if path.in_record:
        r = res.record
        c["event inside the record"] = bool(r.get("in_record"))
        # every counter step one sample period (55 or 56 ticks at 133 Hz): none lost. A polled
        # unit on the wall clock answers when it is asked: a poll a busy host sends late can
        # find the next sample (two periods on), which is the host's delay, not a loss.
        polled_wall = res.speed is not None and r.get("rate_hz", 0) < IMU_NATIVE_HZ
        steps = set(r.get("counter_steps", [0]))
        c["record continuous up to the event"] = steps == {1} or (polled_wall and steps <= {1, 2})
        # what was in flight when the event came: at most one sample and one telemetry tick.
        # A polled sample is timed from its G's send instant: the last one before a silent
        # unit can be a poll and a reply's latency old (a reply the framing held back is kept
        # by the stream's end).
        polled = r.get("rate_hz", 0) < IMU_NATIVE_HZ
        c["record kept up to the event"] = r.get("missing_before_event_s", math.inf) <= \
            1.0 / r.get("rate_hz", math.inf) + (0.5 if polled else 0.1)
    return c


def failed(checks: dict) -> list[str]:
    return [k for k, ok in checks.items() if not ok]


def run_refused_stop(mode: str, work: Path, *, speed: float | None = None,
                     seed: int = 11, timeout_s: float = 240.0) -> ExitResult:
    """A short run whose controller refuses to stop the outer axis (`refuse_stop=mode`,
    `interlock` or `both`): its last step and every safe stop after it are refused."""
    out = Path(work) / "sessions"
    args = ["run", PROCEDURES / "exit_short.yaml", "--out", out, "--seed", seed,
            "--no-calibrate", "--sim-fault", f"refuse_stop={mode}"]
    if speed is not None:
        args += ["--speed", speed]
    run = LiveRun(*args)
    try:
        rc = run.finish(timeout_s)
    finally:
        run.kill()
    res = collect(f"refuse_{mode}", run, rc, out, speed)
    from labkit.core.station import default_station
    from labkit.procedure.plan import compile_plan
    from labkit.session.store import sidecar_path

    res.plan = compile_plan(str(PROCEDURES / "exit_short.yaml"), default_station())
    if res.session is not None:
        side = sidecar_path(res.session, "guardian")
        deadline = time.monotonic() + 20
        while not side.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        import json
        res.record = {"guardian": json.loads(side.read_text()) if side.exists() else {}}
        # It goes on trying for as long as the controller refuses: this one for ever.
        pid = res.record["guardian"].get("guardian_pid")
        if pid and not res.record["guardian"].get("final"):
            import os
            import signal as sig
            try:
                os.kill(int(pid), sig.SIGKILL)
            except OSError:
                pass
    return res


def stop_attempts(log, safe_lines) -> list[float]:
    """The instants at which the plan's safe-stop sequence began at the simulator."""
    safe = list(safe_lines)
    lines = [ln for _, ln in log]
    return [log[i][0] for i in range(len(log)) if lines[i:i + len(safe)] == safe]


def refused_checks(res: ExitResult) -> dict[str, bool]:
    e = res.end_lines
    red = [ln for ln in e if ln.startswith("TABLE NOT CONFIRMED SAFE: ")]
    stop = res.end.get("safe_stop") or {}
    events = [m for _, _, m in res.events]
    guardian = res.record.get("guardian", {})
    return {
        "exit status 3": res.rc == 3,
        "no traceback": "Traceback" not in res.console + res.stdout,
        "console: the red line names the outer axis and its state": bool(red)
        and "outer axis mode" in red[0] and "interlock" in red[0],
        "console: says exit status 3": bool(red) and "exit status 3" in red[0],
        "console: session path last": bool(e) and res.session is not None
        and e[-1] == str(res.session),
        "session: safe stop not confirmed": stop.get("confirmed") is False,
        "session: the refusal recorded": any(m.startswith("TABLE NOT CONFIRMED SAFE after")
                                             for m in events),
        "session: every refused line recorded": any(m.startswith("safe stop: ")
                                                    and "refused (injected fault)" in m
                                                    for m in events),
        "the run tried the safe stop again and again": stop.get("attempts", 0) > 2,
        "the guardian tried it again": len(stop_attempts(res.log, res.plan.safe_stop_acl)) >= 3,
        "guardian sidecar: not confirmed": guardian.get("confirmed") is False,
    }
