"""What the technician sees while a run goes: a banner, one line per step start and end with the
simulated and wall time, progress (bars on a terminal; a line at most every 10 s otherwise), and
at the end, always and in this order: the run status, the table's state read back, the data
quality, and the session path as the last line.

Output never wraps mid-phrase and never fails the run: a closed terminal (SIGHUP) makes writes
fail, and they are dropped.
"""
from __future__ import annotations

import collections
import contextlib
import sys
import threading
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.text import Text

NON_TTY_PROGRESS_S = 10.0      # at most one progress line this often (wall seconds) off a terminal
TICK_S = 0.5                   # how often the ticker prints queued lines and looks at the step


def _console(stream) -> Console:
    # A console that never wraps: a log line is one line whatever the terminal width.
    return Console(file=stream, highlight=False, soft_wrap=True, emoji=False)


class RunUI:
    """The run's console on stderr. Engine hooks: banner, attach, log, signal, start_step,
    advance, end_step, live. Every line is plain text (no markup), stamped with the wall time
    since labkit started and the run's own (simulated) time."""

    def __init__(self, quiet: bool = False, stream=None, wall=time.monotonic):
        self.stream = stream or sys.stderr
        self.err = _console(self.stream)
        self.quiet = quiet
        self.tty = self.err.is_terminal
        self._wall = wall
        self._progress: Progress | None = None
        self._t0_wall = wall()
        self._clock = None
        self._t0_run = 0.0
        self._steps_total = 0
        self._overall = self._step_task = None
        self._step = None                 # the step running now
        self._step_t0 = 0.0               # its start, clock time
        self._last_line_wall = self._t0_wall
        self._before_s = 0.0
        self._total_s = 1.0
        self._lock = threading.Lock()
        self._ended = False               # the engine is done: what is left is bookkeeping
        self._live = False                # the engine is running steps
        self._pending: collections.deque = collections.deque()   # lines from signal handlers
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

    # -- plumbing -----------------------------------------------------------------------------
    def _emit(self, text: str, style=None) -> None:
        try:
            self.err.print(Text(text, style=style))
        except (OSError, ValueError):
            pass                      # the terminal is gone (SIGHUP): the session keeps the log

    def _drain(self) -> None:
        while True:
            try:
                text, style = self._pending.popleft()
            except IndexError:
                return
            self._emit(text, style)

    def _print(self, text: str, style=None) -> None:
        self._drain()                 # a signal's line goes before whatever follows it
        self._emit(text, style)

    def _start_ticker(self) -> None:
        if self._ticker is None:
            self._ticker = threading.Thread(target=self._tick, name="ui-ticker", daemon=True)
            self._ticker.start()

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            try:
                self._drain()
                if self._live:
                    self.advance(self._step)
            except Exception:     # the console is never a reason to disturb the run
                pass

    def close(self) -> None:
        """Stop the ticker and print what is still pending; before the end block."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(timeout=2.0)
        self._drain()

    def _stamp(self) -> str:
        wall = self._wall() - self._t0_wall
        run = self._run_s()
        return f"{time.strftime('%H:%M:%S')} [wall {wall:7.1f} s" + \
            (f", run {run:8.1f} s]" if run is not None else "]")

    def _run_s(self) -> float | None:
        return self._clock.now() - self._t0_run if self._clock is not None else None

    def _line(self, text: str, style=None) -> None:
        self._last_line_wall = self._wall()
        self._print(f"{self._stamp()} {text}", style)

    # -- run hooks ----------------------------------------------------------------------------
    def banner(self, station, prep, sims) -> None:
        plan = prep.plan
        self._steps_total = len(plan.steps)
        self._total_s = max(plan.total_duration_s, 1e-9)
        self._start_ticker()
        proc = prep.procedure
        self._print(f"procedure {plan.name}: {proc.path} ({proc.source}, sha256 {proc.sha256[:12]}); "
                    f"{self._steps_total} steps, about {_duration(plan.total_duration_s)} of "
                    f"procedure time")
        if sims is not None:
            what = []
            if station.is_simulated_imu:
                what.append(f"IMU simulator on {sims.imu_port}")
            if station.is_simulated_table and sims.table_resource is not None:
                what.append(f"table simulator on {sims.table_resource}")
            if getattr(sims, "gps_port", None):
                drive = (sims.truth or {}).get("drive")
                what.append(f"GPS simulator on {sims.gps_port}"
                            + (f" (drive {drive['scenario']!r})" if drive else ""))
            clock = ("virtual time, as fast as the simulators answer (--speed 1 for real time)"
                     if sims.virtual else f"simulated clock at {sims.speed:g}x real time")
            self._print("SIMULATED RUN: " + ", ".join(what) + f"; {clock}; the session is "
                        "flagged simulated", "bold yellow")

    def notice(self, text: str, style=None) -> None:
        """A line outside the run's log (no stamp): what a command found before it began."""
        self._print(text, style)

    def attach(self, clock, t0_s: float) -> None:
        self._clock, self._t0_run = clock, t0_s

    def log(self, message: str, level: str = "info") -> None:
        if self.quiet and level == "info":
            return
        self._line(message, {"warning": "yellow", "error": "bold red"}.get(level))

    def signal(self, reason: str, first: bool, running: bool) -> None:
        """Called from a signal handler, so it only queues the line: printing here could
        re-enter a print the handler interrupted. The ticker or the next line prints it."""
        if not running:
            text = f"{reason}: the run will not start"
        elif self._ended:
            said = reason.split(": straight to the safe state")[0]
            text = f"{said}: the procedure has ended and the table's safe stop has run; finishing"
        elif first:
            text = (f"{reason}: stopping; what was recorded is kept, then the table goes to its "
                    "safe state (Ctrl-C again: straight to the safe state)")
        else:
            text = reason if "safe state" in reason else f"{reason}: going straight to the safe state"
        self._pending.append((f"{self._stamp()} {text}", "yellow"))

    def start_step(self, step) -> None:
        with self._lock:
            self._step = step
            self._step_t0 = self._clock.now() if self._clock is not None else 0.0
            if self._progress is not None:
                if self._step_task is not None:
                    self._progress.remove_task(self._step_task)
                self._step_task = self._progress.add_task(
                    f"  {step.index + 1}/{self._steps_total} {step.kind}",
                    total=max(step.expected_s, 1e-9), done="")
        self._last_line_wall = self._wall()

    def advance(self, step, done_s: float | None = None) -> None:
        """Progress of the running step: bars on a terminal; otherwise a line when none was
        printed for NON_TTY_PROGRESS_S of wall time. Called by the engine while it waits, and
        by the live display's ticker for steps that wait inside a driver (moves)."""
        with self._lock:
            if step is None or step is not self._step:
                return
            if done_s is None:
                done_s = self._clock.now() - self._step_t0 if self._clock is not None else 0.0
            if self._progress is not None:
                shown = min(done_s, step.expected_s)
                self._progress.update(self._step_task, completed=shown,
                                      done=f"{done_s:6.1f}/{step.expected_s:.0f} s")
                self._progress.update(self._overall, completed=self._before_s + shown,
                                      done=f"{self._before_s + shown:6.1f}/{self._total_s:.0f} s")
                return
            if self.quiet or self._wall() - self._last_line_wall < NON_TTY_PROGRESS_S:
                return
            self._last_line_wall = self._wall()     # claimed here: the ticker and the engine race
        self._line(f"  step {step.index + 1}/{self._steps_total} {step.kind}: "
                   f"{_progress_text(done_s, step.expected_s, step.worst_s)}")

    def end_step(self, step) -> None:
        with self._lock:
            self._before_s += step.expected_s
            self._step = None
            took = self._clock.now() - self._step_t0 if self._clock is not None else None
            if self._progress is not None:
                self._progress.update(self._step_task, completed=step.expected_s)
                self._progress.update(self._overall, completed=self._before_s,
                                      done=f"{self._before_s:6.1f}/{self._total_s:.0f} s")
        if not self.quiet:
            self._line(f"  step {step.index + 1}/{self._steps_total} {step.kind} ended" +
                       (f" after {took:.1f} s" if took is not None else ""))

    @contextlib.contextmanager
    def live(self):
        """While the engine runs: rich bars on a terminal, lines otherwise; the ticker keeps
        either going through steps that wait inside a driver."""
        self._start_ticker()
        if self.tty and not self.quiet:
            self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                      TextColumn("{task.fields[done]}"), TimeRemainingColumn(),
                                      console=self.err, transient=False)
            self._overall = self._progress.add_task("procedure", total=self._total_s, done="")
            # A terminal that closes (SIGHUP) makes every write fail: the bars just stop, and
            # the run goes on to its end record.
            try:
                self._progress.start()
            except (OSError, ValueError):
                self._progress = None
        self._live = True
        try:
            yield
        finally:
            self._live = False
            self._ended = True
            with self._lock:
                progress, self._progress = self._progress, None
            if progress is not None:
                try:
                    progress.stop()
                except (OSError, ValueError):
                    pass


def _duration(t_s: float) -> str:
    if t_s < 120:
        return f"{t_s:.0f} s"
    if t_s < 7200:
        return f"{t_s / 60:.1f} min"
    return f"{t_s / 3600:.1f} h"


def _progress_text(done_s: float, expected_s: float, worst_s: float) -> str:
    if done_s <= expected_s or expected_s <= 0:
        pct = f" ({100 * done_s / expected_s:.0f} %)" if expected_s > 0 else ""
        return f"{done_s:.0f} of {expected_s:.0f} s{pct}"
    return f"{done_s:.0f} s, longer than the expected {expected_s:.0f} s (at most {worst_s:.0f} s)"


def end_lines(result) -> list[tuple[str, str | None]]:
    """The end of every run, in order: status, the table read back, data quality, the path.
    (text, style) pairs; the path is the last line."""
    out: list[tuple[str, str | None]] = []
    out.append((f"status: {result.status} ({result.reason})", None))
    if getattr(result, "no_table", False):
        out.append(("table: none (a field run: no table was opened or commanded)", None))
    elif result.table_safe is None:
        out.append(("table: never commanded by this run", None))
    elif result.table_safe:
        out.append((f"table safe: {result.table_state} (read back)", "green"))
    else:
        out.append((f"TABLE NOT CONFIRMED SAFE: {result.table_state}. Check the table before "
                    f"anyone approaches it; exit status 3", "bold white on red"))
        if getattr(result, "guardian_note", None):
            out.append((f"note: {result.guardian_note}", "bold red"))
    if result.found_live:
        out.append((f"note: the table was found live at start ({result.found_live}) and made "
                    f"safe first", "yellow"))
    q = result.quality
    if q:
        loss = q.get("loss_fraction")
        clock = q.get("timing_clock") or ""
        amb, over = q.get("timing_ambiguous_reads", 0), q.get("timing_conflict_reads", 0)
        times = (f"; sample times: {clock}" if clock else "") + (
            f", {amb} reads fitting several counter wraps (the byte count and the nominal rate "
            "chose)" if amb else "") + (f", {over} reads overruled by their receive time"
                                        if over else "")
        out.append((f"data quality: {q.get('samples', 0)} samples, "
                    f"{q.get('recorded_in_segments', 0)} of {q.get('expected_in_segments', 0)} "
                    f"expected in records ({'n/a' if loss is None else f'{100 * loss:.2f} % lost'}), "
                    f"{q.get('bad_packets', 0)} bad packets, timing: "
                    f"{q.get('timing_backward', 0)} backward, {q.get('timing_gaps', 0)} gaps, "
                    f"{q.get('timing_duplicates', 0)} duplicates, longest interval "
                    f"{1e3 * q.get('timing_longest_interval_s', 0.0):.1f} ms{times}",
                    "yellow" if q.get("timing_faults") or q.get("bad_packets")
                    or "refused" in clock or over else None))
    if q and "gps_fixes" in q:
        a = q.get("gps_alignment") or {}
        align = (f"receiver {-a['offset_s']:+.4f} s from the session clock"
                 if a.get("method") == "lower-envelope" and a.get("offset_s") is not None
                 else f"alignment {a.get('method', 'none')}")
        out.append((f"gps: {q['gps_fixes']} epochs with a fix, {q['gps_no_fix']} without, "
                    f"{q['gps_bad_lines']} bad lines, link {q['gps_link']}; {align}",
                    "yellow" if q["gps_link"] != "ok" or q["gps_bad_lines"] else None))
    if result.error:
        out.append((f"error: {result.error}", "bold red"))
    if result.calibration_error:
        out.append((f"calibration failed: {result.calibration_error}", "yellow"))
    comp = getattr(result, "compensation", None)
    if comp:
        out.append((f"compensated samples recorded (imu_compensated/) with the model "
                    f"{comp['model_file']} (sha256 {comp['model_sha256'][:12]})", None))
    if getattr(result, "compensation_error", None):
        out.append((f"compensation failed: {result.compensation_error}", "yellow"))
    out.append((str(result.path) if result.path is not None else "no session file was written",
                None))
    return out


def print_end(result, calibration_table: str | None = None, stream=None) -> None:
    out = _console(stream or sys.stdout)
    lines = end_lines(result)
    for text, style in lines[:-1]:
        _safe(out, text, style)
    if calibration_table:
        _safe(out, calibration_table, None)
    _safe(out, lines[-1][0], None)


def _safe(console: Console, text: str, style) -> None:
    try:
        console.print(Text(text, style=style))      # never markup: "[ppm]" is text
    except (OSError, ValueError):
        pass
