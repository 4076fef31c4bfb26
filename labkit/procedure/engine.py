"""Executes a compiled plan, and ends, whatever happens, with the table in its safe state read back.

The engine sends the plan's objects and nothing else: the start lines, each step's lines, the
safe-stop lines. It waits on the clock (so in virtual time it takes no wall time) and every wait
ends at once when something asks it to: a stop request (Ctrl-C, a signal), a lost IMU link, a
table fault, a failing session write. The first stop request ends the current step cleanly (a
record keeps what it has); a second one skips waiting for samples still in flight.
"""
from __future__ import annotations

import math
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from labkit.core.axes import AXES
from labkit.core.clock import Clock, next_on_grid, wake_event
from labkit.core.errors import LabkitError, LinkLost, SessionError, TableError, TableFault
from labkit.core.status import EndStatus
from labkit.instruments.protocols import Cancelled, Imu, SafeStopReport, Table
from labkit.procedure.acquisition import ImuAcquisition, SampleMark
from labkit.procedure.table_look import look
from labkit.procedure.telemetry import TablePoller
from labkit.procedure.checks import run_check
from labkit.procedure.plan import SEGMENT_TAIL_S, Plan
from labkit.procedure.steps import (CheckStep, ImuStep, MoveStep, RateStep, RecordStep, ServoStep,
                                    Step, StopStep, WaitStep, WarmupStep)
from labkit.procedure.prepare import DISK_RESERVE_BYTES, free_bytes
from labkit.session.writer import is_disk_full

if TYPE_CHECKING:
    from labkit.procedure.field import NoTelemetry

TICK_S = 1.0          # progress granularity of long waits (clock seconds)
# A stop that is not confirmed is tried again (labkit.instruments.stopping) for this long of
# clock time before a run with a guardian hands the table over to it; without one it goes on
# trying for as long as it takes.
STOP_PATIENCE_S = 5.0
SAY_EVERY_S = 5.0     # while the stop is not confirmed: a console line this often
DISK_WATCH_S = 1.0    # clock seconds between looks at the session disk's free space
HOLD_MIN_S = 5.0      # a static segment at least this long reads telemetry at the hold rate


def _strip_path(err: BaseException, writer) -> str:
    """The writer's error without the session path in front (the end lines print the path)."""
    text = " ".join(str(err).split())
    head = f"{getattr(writer, 'path', '')}: "
    text = text[len(head):] if text.startswith(head) else text
    if "writing the session failed" not in text:
        text = f"writing the session failed: {text}"
    if is_disk_full(err) and not text.startswith("disk full"):
        text = f"disk full: {text}"
    return text


class StopRequested(Exception):
    """The operator or a signal asked the procedure to end."""


class CheckFailed(LabkitError):
    pass


class RecordingFailed(LabkitError):
    """The session could not take the data (disk full, file error); the table was stopped."""


@dataclass
class EndState:
    status: EndStatus
    reason: str
    traceback: str | None = None
    safe_stop: SafeStopReport | None = None
    found_live: str | None = None

    @property
    def table_safe(self) -> bool:
        return self.safe_stop is not None and self.safe_stop.confirmed


@dataclass
class Segment:
    label: str
    kind: str
    t_start_s: float
    t_end_s: float
    n_samples: int
    expected_samples: float

    @property
    def missing_samples(self) -> float:
        """Samples lost: a window of D s at f Hz holds D*f samples give or take one at its
        edges (where the first and last instants fall), so one short is not a loss."""
        return max(0.0, self.expected_samples - self.n_samples - 1.0)


@dataclass
class _Stop:
    reason: str
    immediate: bool = False
    count: int = 1
    times_s: list = field(default_factory=list)    # clock time of each request
    noted: int = 0                                  # requests already written as events


class Engine:
    def __init__(self, plan: Plan, imu: Imu, table: Table | None, writer, clock: Clock, *,
                 t0_s: float, ui=None, telemetry_hz: float = 10.0,
                 telemetry_hold_hz: float | None = None):
        # table None: a field procedure (labkit.procedure.field), which never reaches the table
        self.plan, self.imu, self.writer, self.clock = plan, imu, writer, clock
        self._table = table
        self.t0_s = t0_s
        self.ui = ui
        self.wake = wake_event(clock)
        self.recorder = ImuAcquisition(writer, clock, t0_s, plan.imu_rate_hz,
                                       stats=lambda: imu.stats, on_error=self.wake.set)
        self.poller: TablePoller | NoTelemetry = TablePoller(
            table, writer, clock, t0_s, AXES, rate_hz=telemetry_hz, on_event=self.wake.set,
            hold_rate_hz=telemetry_hold_hz)
        self.poller.on_warning = self.event
        # The first failed session write, from whichever thread made it, with its clock time:
        # the run stops on it at once, not at its next append.
        self.write_error: Exception | None = None
        # the record's end mark while it waits for its last samples (a second stop ends that)
        self._tail_mark: SampleMark | None = None
        self.write_failed_at_s: float | None = None
        if hasattr(writer, "on_error"):
            writer.on_error = self._write_failed
        # Why the controller can no longer be trusted (it lost what it was told), once known.
        self.lost_state: str | None = None
        self.guardian: Any = None     # a table run's guardian (labkit.procedure.guardian_link)
        self.found_before: Any = None  # the table as the run found it (procedure.table_look)
        self.handed_over: str | None = None     # the table left to the guardian to stop
        self.restarted: str | None = None       # what a link back during the stop showed
        self._disk_looked_at = -math.inf
        self.disk_low: str | None = None
        if isinstance(self.poller, TablePoller):
            self.poller.on_tick = self._disk_from_telemetry
        if table is not None and hasattr(table, "verify"):
            table.on_link_event = self._link_event
            table.verify = self._verify_controller
        self.stop: _Stop | None = None
        self.segments: list[Segment] = []
        self.streaming = False
        self.started = False            # the first command line has been sent: we own the table
        self.shut_down = False
        self.clock_model: dict | None = None
        # (axis, mode letter) -> (rate, acceleration): profiler limits steps have set since the
        # start, which the controller must hold instead of the station's
        self._limits_in_force: dict[tuple[str, str], tuple[float, float]] = {}
        self._handlers: dict[type, Callable[[Any], None]] = {
            ServoStep: self._servo, MoveStep: self._move, RateStep: self._rate,
            StopStep: self._stop_axes, WaitStep: self._wait, WarmupStep: self._warmup,
            ImuStep: self._imu, RecordStep: self._record, CheckStep: self._check}

    @property
    def has_table(self) -> bool:
        return self._table is not None

    def extra_quality(self) -> dict:
        """The data-quality figures of instruments beyond the IMU (a field run's receiver)."""
        return {}

    @property
    def table(self) -> Table:
        if self._table is None:
            raise TableError("this procedure runs without a table")
        return self._table

    # -- requests from outside (signal handlers, other threads) ------------------------------
    def request_stop(self, reason: str, immediate: bool = False) -> None:
        """Safe to call from a signal handler: no lock, no I/O; the event is written later."""
        t = self.clock.now()
        if self.stop is None:
            self.stop = _Stop(reason, immediate, times_s=[t])
        else:
            self.stop.count += 1
            self.stop.times_s.append(t)
            if not self.stop.immediate:       # a second request upgrades the first: say so
                self.stop.reason = reason
            self.stop.immediate = True
        tail = self._tail_mark
        if tail is not None and self.stop.immediate:
            tail.done.set()                   # no waiting for samples still in flight
        self.wake.set()

    def _write_failed(self, err: Exception) -> None:
        if self.write_error is None:
            self.write_failed_at_s = self.now_s()
            self.write_error = err
        self.wake.set()

    def _note_stops(self) -> None:
        """Each stop request as an event at the instant it was made."""
        st = self.stop
        if st is None:
            return
        while st.noted < len(st.times_s):
            k, t = st.noted, st.times_s[st.noted]
            st.noted += 1
            what = "stop requested" if k == 0 else f"stop requested again ({k + 1})"
            try:
                self.writer.add_event(t - self.t0_s, "warning", f"{what}: {st.reason}")
            except Exception:
                pass

    def _stop_reason(self) -> str:
        return self.stop.reason if self.stop is not None else "stop requested"

    # -- time ---------------------------------------------------------------------------------
    def now_s(self) -> float:
        return self.clock.now() - self.t0_s

    def event(self, message: str, level: str = "info") -> None:
        self._note(level, message)
        if self.ui is not None:
            self.ui.log(message, level)

    def _note(self, level: str, message: str) -> None:
        """An event that must not stop the run's end when the session itself is failing."""
        try:
            self.writer.add_event(self.now_s(), level, message)
        except Exception:
            pass

    def _link_event(self, text: str, level: str) -> None:
        self.event(text, level)

    def _verify_controller(self) -> None:
        """After a reconnection, before anything else goes: the controller must still hold the
        limits it was told and every axis the plan has closed. TableError (and the run ends)
        when not: a controller that restarted turns on its factory limits."""
        held = self.table.read_limits(dict(self._limits_in_force))
        problems = list(held.mismatches)
        expect = self.poller.expect
        if expect is not None:
            states = self.table.axis_states()
            problems += [f"{a} axis interlock {states[a].interlock}, the plan has it closed"
                         for a, e in expect.axes.items()
                         if e.closed_required and states[a].interlock != "close"]
        if problems:
            self.lost_state = (f"{self.table.resource}: after the reconnection the controller "
                               "does not hold what it was told (it restarted, or lost its "
                               "state): " + "; ".join(problems))
            self.wake.set()
            raise TableError(self.lost_state)
        self.event("after the reconnection the controller holds the limits it was told and "
                   "every axis as the plan has it (read back)")

    def _watch(self) -> None:
        """Raise if the run must end now; called after every wait and between steps."""
        self._note_stops()
        if self.lost_state is not None:
            raise TableError(self.lost_state)
        if self.guardian is not None:
            self.guardian.check()
        # The session first: a failing write also fails the recorder and the IMU's consumer.
        err = self.write_error or self.recorder.error or self.poller.write_error
        if err is not None:
            raise RecordingFailed(_strip_path(err, self.writer))
        self._watch_disk()
        err = self.imu.error
        if err is not None and self.streaming:
            if isinstance(err, LinkLost):
                raise LinkLost(f"IMU link lost: {err}")
            raise RecordingFailed(f"recording the IMU stream failed: {type(err).__name__}: {err}")
        if self.poller.fault:
            raise TableFault(self.poller.fault)
        if self.poller.error is not None:
            raise LinkLost(f"table link lost: {self.poller.error}")
        if self.stop is not None:
            raise StopRequested(self.stop.reason)

    def _watch_disk(self) -> None:
        """A disk that fills is found before a write fails: below the reserve the record ends
        and the table stops, with room left to close the session. Looked at once a second of
        clock time, by the engine and by the telemetry thread (which also runs while a motion
        step waits in the driver); either tells the other through `disk_low`."""
        if self.disk_low is not None:
            raise RecordingFailed(self.disk_low)
        now = self.clock.now()
        path = getattr(self.writer, "path", None)
        if path is None or now - self._disk_looked_at < DISK_WATCH_S:
            return
        self._disk_looked_at = now
        free = free_bytes(path.parent)
        if free is not None and free < DISK_RESERVE_BYTES:
            self.disk_low = (
                f"disk almost full: {free / 1e6:.2f} MB free in {path.parent}, below the "
                f"{DISK_RESERVE_BYTES / 1e6:g} MB kept to close the session; the record ends "
                "here and the table stops")
            self.wake.set()
            raise RecordingFailed(self.disk_low)

    def _disk_from_telemetry(self) -> None:
        try:
            self._watch_disk()
        except RecordingFailed:
            pass                          # disk_low is set: the engine raises it

    def _sleep(self, duration_s: float, step: Step | None = None) -> None:
        start = self.clock.now()
        end = start + duration_s
        while True:
            self._watch()
            now = self.clock.now()
            if self.ui is not None and step is not None:
                self.ui.advance(step, min(duration_s, now - start))
            if end - now <= 0:
                return
            # Look again at the next instant of the grid periodic work shares: in virtual time
            # telemetry reads then too, so the look costs no lockstep round of its own.
            tick = next_on_grid(now, TICK_S)
            self.clock.wait(self.wake, min(end, tick) - now)

    # -- run ----------------------------------------------------------------------------------
    def run(self) -> EndState:
        end = EndState(EndStatus.FAILED, "did not start")
        try:
            found = self._start()
            end.found_live = found
            for step in self.plan.steps:
                self._watch()
                self._run_step(step)
            end = EndState(EndStatus.COMPLETED, "all steps done", found_live=found)
        except StopRequested:
            end = EndState(EndStatus.INTERRUPTED, self._stop_reason(), found_live=end.found_live)
        except Cancelled:
            try:
                self._watch()
                end = EndState(EndStatus.FAILED, "a wait was cancelled without a cause",
                               found_live=end.found_live)
            except StopRequested:
                end = EndState(EndStatus.INTERRUPTED, self._stop_reason(), found_live=end.found_live)
            except LabkitError as e:
                end = EndState(EndStatus.ABORTED, str(e), traceback.format_exc(), found_live=end.found_live)
        except LabkitError as e:
            end = EndState(EndStatus.ABORTED, str(e), traceback.format_exc(), found_live=end.found_live)
        except Exception as e:  # a bug must still leave the table safe and the data saved
            end = EndState(EndStatus.FAILED, f"internal error: {type(e).__name__}: {e}",
                           traceback.format_exc(), found_live=end.found_live)
        finally:
            end.safe_stop = self.shutdown()
        if self.restarted is not None:
            end.reason += f"; {self.restarted}"
        self._note_stops()
        if end.status == EndStatus.INTERRUPTED:
            end.reason = self._stop_reason()       # a request during the step's end upgrades it
        level = "info" if end.status == EndStatus.COMPLETED else "error"
        self._note(level, f"end: {end.status}: {end.reason}")
        return end

    def _start(self) -> str | None:
        """Axes present, the table found as it is, then the plan's start lines and the limits
        read back. Returns a description of a live table found (already made safe), or None."""
        self.table.check_axes()
        found = self._found_before() or self._found_live()
        self.started = True
        self._send(self.plan.start_acl)
        self._check_limits()
        self.poller.watch(self.plan.expectation(-1))
        if self.guardian is not None:
            self.guardian.watch()
        self.poller.start()
        return found

    def _send(self, lines) -> None:
        """Every command line goes through here: not one while the run must end (a fault, a
        lost link, a stop request, the guardian's word, a full disk: all that _watch sees)."""
        self._watch()
        self.table.send(lines)

    def _found_before(self) -> str | None:
        """A live table the run found and made safe before its session existed: recorded."""
        look = self.found_before
        if look is None or not look.is_live:
            return None
        what = look.summary()
        self.event(f"found the table live: {what}; it was brought to the safe state first, "
                   "before anything else was sent", "warning")
        if look.stop is not None:
            self._log_stop(look.stop)
        self.started = True
        return what

    def _found_live(self) -> str | None:
        found = look(self.table)
        if not found.is_live:
            return None
        what = found.summary()
        self.event(f"found the table live: {what}; bringing it to the safe state first", "warning")
        self.started = True
        report = self.table.safe_stop(self.plan.safe_stop_acl)
        self._log_stop(report)
        if not report.confirmed:
            raise TableError(f"found the table live ({what}) and could not make it safe: "
                             f"{report.summary()}")
        return what

    def _check_limits(self) -> None:
        """What the controller holds must be what the plan told it: it enforces the envelope
        whatever is sent later. A mismatch refuses the run before anything moves."""
        held = self.table.read_limits(dict(self._limits_in_force))
        if held.mismatches:
            raise TableError(f"{self.table.resource}: the controller does not hold the station's "
                             "limits, refusing to move: " + "; ".join(held.mismatches))
        if self.table.watchdog is not None:
            self.table.note_watchdog_armed()

    def shutdown(self) -> SafeStopReport | None:
        """The table first: nothing else matters as much as stopping what moves."""
        if self.shut_down:
            return None
        self.shut_down = True
        report = None
        self.poller.halt()                 # no telemetry query between the safe-stop lines
        if self.started:
            if self.guardian is not None:
                self.guardian.stopping()
            reconnects = getattr(self.table, "reconnects", 0)
            report = self.table.safe_stop(self.plan.safe_stop_acl)
            self._log_stop(report)
            if not report.confirmed:
                report = self._keep_stopping(report)
            if report.confirmed and getattr(self.table, "reconnects", 0) > reconnects:
                self._held_after_stop()
        self.poller.stop()
        try:
            self.imu.stop_stream()
        except Exception as e:
            self._note("warning", f"IMU stop: {e}")
        self.streaming = False
        self.clock_model = self.recorder.close()
        return report

    def _held_after_stop(self) -> None:
        """The link came back during the stop: what the controller holds now says whether it
        restarted (its factory limits back) or only the link failed."""
        try:
            held = self.table.read_limits(dict(self._limits_in_force))
        except Exception as e:  # noqa: BLE001 - the table is safe; this only explains
            self._note("warning", f"after the stop, the controller's limits could not be read: {e}")
            return
        if held.mismatches:
            self.restarted = ("when the link came back the controller no longer held the limits "
                              "it was told (it restarted, or lost its state): "
                              + "; ".join(held.mismatches))
            self.event(self.restarted, "error")

    def _keep_stopping(self, first: SafeStopReport) -> SafeStopReport:
        """Nobody gives up while the table may be moving: the stop again and again, with a
        growing pause; after STOP_PATIENCE_S a living guardian takes over (it holds the locks
        and goes on for as long as it takes), else the run itself goes on."""
        from labkit.instruments.stopping import stop_until_confirmed

        said = [-1e9]
        g = self.guardian

        def attempt(report, total, elapsed):
            self._note("error", f"TABLE NOT CONFIRMED SAFE after {total} attempts over "
                                f"{elapsed:.1f} s: {report.summary()}; trying again")
            if self.clock.now() - said[0] >= SAY_EVERY_S and self.ui is not None:
                said[0] = self.clock.now()
                self.ui.log(f"TABLE NOT CONFIRMED SAFE after {total} attempts over "
                            f"{elapsed:.0f} s: {report.summary()}; trying again (the table's "
                            "lock is held meanwhile)", "error")

        report = first
        while True:
            # A living guardian gets the table after a while; without one (or once it is gone)
            # there is no end to trying.
            alive = g is not None and g.alive
            report = stop_until_confirmed(self.table, self.plan.safe_stop_acl, self.clock,
                                          patience_s=STOP_PATIENCE_S if alive else None,
                                          on_attempt=attempt, first=report)
            if report.confirmed:
                break
            if g is not None and g.alive:
                self.handed_over = (f"the guardian (pid {g.pid}) goes on trying to stop the "
                                    "table, holding its lock, until the read-back confirms it")
                g.hand_over(f"the run's own stop was not confirmed after {report.attempts} "
                            f"attempts: {report.summary()}")
                self._note("error", f"handed the table to its guardian: {self.handed_over}")
                break
        self._log_stop(report)
        return report

    def _log_stop(self, report: SafeStopReport) -> None:
        for line, outcome in report.lines:
            self._note("info" if outcome == "ok" else "error", f"safe stop: {line}: {outcome}")
        if report.confirmed:
            # On the console too, stamped: the moment the table is known safe, before the
            # session closes and long before any calibration.
            self.event(f"table safe: {report.summary()} (read back, attempt {report.attempts})")
        else:
            self._note("error", f"TABLE NOT CONFIRMED SAFE after {report.attempts} attempts: "
                                f"{report.summary()}")

    # -- steps --------------------------------------------------------------------------------
    def _run_step(self, step: Step) -> None:
        self.event(f"step {step.index + 1}/{len(self.plan.steps)} (line {step.line}): "
                   f"{step.description}")
        # What the table may do from the step's first line on; the end of the step before is
        # the start of this one's allowance.
        self.poller.watch(self.plan.expectation(step.index))
        if self.guardian is not None:
            self.guardian.step(step.index)
        if self.ui is not None:
            self.ui.start_step(step)
        done = False
        try:
            self._handlers[type(step)](step)
            done = True
        finally:
            if self.ui is not None:
                self.ui.end_step(step, early=not done)     # a stop or a fault cut it short

    def _servo(self, step: ServoStep) -> None:
        if not step.on:
            self.poller.servoed.difference_update(step.axes)
        self._send(step.acl)
        if step.on:
            self.poller.servoed.update(step.axes)
        elif step.expected_s > 0:           # an axis was turning: see it come to rest
            self.table.wait_at_rest(step.axes, timeout_s=step.worst_s, cancel=self.wake)

    def _move(self, step: MoveStep) -> None:
        self._send(step.acl)
        self.table.wait_in_position(step.axes, timeout_s=step.worst_s, cancel=self.wake)

    def _rate(self, step: RateStep) -> None:
        n = step.limit_lines
        if n:
            # The ramp's own acceleration limit, read back before the demand: a controller that
            # acknowledged it and kept another would ramp at that one.
            self._send(step.acl[:n])
            self._limits_in_force = {(a, m): (r, acc) for a, m, r, acc in step.limits_in_force}
            replies = [self.table.query(q) for q in step.limit_queries]
            held = self.table.parse_limits({step.axis: self.plan.station.axis(step.axis)},
                                           replies, dict(self._limits_in_force))
            if held.mismatches:
                raise TableError(f"{self.table.resource}: the controller does not hold the "
                                 f"limit of line {step.line}, not turning the {step.axis} axis: "
                                 + "; ".join(held.mismatches))
        self._send(step.acl[n:])
        self.table.wait_rate_steady(step.axis, step.rate_dps, timeout_s=step.worst_s,
                                    tol_dps=step.tolerance_dps, settle_s=step.settle_s,
                                    cancel=self.wake)

    def _stop_axes(self, step: StopStep) -> None:
        self._send(step.acl)
        self.table.wait_at_rest(step.axes, timeout_s=step.worst_s, cancel=self.wake)

    def _wait(self, step: WaitStep) -> None:
        self._sleep(step.duration_s, step)

    def _imu(self, step: ImuStep) -> None:
        if self.streaming:
            self.imu.stop_stream()
            self.streaming = False
        for name in step.imu:
            if name == "scaled":
                self.imu.set_scaled()
        self.recorder.set_nominal_rate(step.rate_hz)
        self.imu.start_stream(self.recorder, mode=step.mode,
                              rate_hz=None if step.mode == "continuous" else step.rate_hz,
                              on_error=lambda e: self.wake.set())
        self.streaming = True
        self.event(f"IMU streaming: {step.mode} at {step.rate_hz:g} Hz")

    def _warmup(self, step: WarmupStep) -> None:
        self._segment(step, "warmup", "warmup", step.duration_s, step.reference)

    def _record(self, step: RecordStep) -> None:
        self._segment(step, step.label, step.reference.kind, step.duration_s, step.reference)

    def _segment(self, step, label, kind, duration_s, reference) -> None:
        # A static segment holds the table still: telemetry reads at its hold rate until the
        # next step, which may move it. Not in a short one: its attitude is fitted to the
        # read-backs, and it needs a few.
        self.poller.hold(reference.kind == "static" and not any(reference.rate_dps)
                         and duration_s >= HOLD_MIN_S)
        try:
            self._segment_held(step, label, kind, duration_s, reference)
        finally:
            self.poller.hold(False)

    def _segment_held(self, step, label, kind, duration_s, reference) -> None:
        t_start = self.now_s()
        start_mark = self.recorder.mark(t_start)
        # Open in the file from its start: a run that dies mid-record (kill -9, a full disk)
        # leaves a segment reaching its last sample, which the calibration can use.
        row = self._open_segment(step, label, kind, t_start, reference)
        urgent = False
        try:
            self._sleep(duration_s, step)
        except StopRequested:
            urgent = self.stop is not None and self.stop.immediate
            raise
        except BaseException:
            urgent = True   # a fault: the safe stop must not wait for packets still in flight
            raise
        finally:
            # However the segment ends, what was recorded is kept and labelled.
            t_end = self.now_s()
            end_mark = self.recorder.mark(t_end)
            if self.streaming and self.imu.error is None and not urgent:
                # A second stop request while this waits ends the wait (request_stop).
                self._tail_mark = end_mark
                if not (self.stop is not None and self.stop.immediate):
                    # First until the sample of that instant is due: in virtual time that is
                    # an instant the clock stops at, so the sample is read then, not at the
                    # next step of telemetry.
                    due_s = min(1.5 / self.plan.imu_rate_hz, SEGMENT_TAIL_S)
                    if not self.clock.wait(end_mark.done, due_s):
                        self.clock.wait(end_mark.done, SEGMENT_TAIL_S - due_s)
                self._tail_mark = None
            n = self.recorder.resolve(end_mark) - self.recorder.resolve(start_mark)
            self._close_segment(row, label, kind, t_start, t_end, n)

    def _open_segment(self, step, label, kind, t_start, reference) -> int | None:
        attitude = [float(v) if v is not None else 0.0 for v in reference.attitude_deg]
        try:
            return self.writer.add_segment(label, kind, step.index, t_start, None,
                                           attitude_deg=tuple(attitude),
                                           rate_dps=reference.rate_dps)
        except SessionError as e:
            self.recorder.error = self.recorder.error or e
            return None

    def _close_segment(self, row, label, kind, t_start, t_end, n) -> None:
        fit = self.poller.fit_segment(t_start, t_end)
        attitude = [float(x) for x in fit[0]] if fit is not None else None  # the read-back
        if row is not None:
            try:
                self.writer.end_segment(row, t_end, attitude_deg=attitude)
            except SessionError as e:
                self.recorder.error = self.recorder.error or e
        self.segments.append(Segment(label, kind, t_start, t_end, n,
                                     (t_end - t_start) * self.plan.imu_rate_hz))
        self.event(f"segment {label!r} ({kind}): {t_end - t_start:.1f} s, {n} samples")

    def _check(self, step: CheckStep) -> None:
        ok, message = run_check(self, step)
        self.event(f"check: {message}", "info" if ok else "error")
        if not ok:
            raise CheckFailed(f"check failed (line {step.line}): {message}")
