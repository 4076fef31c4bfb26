"""What the technician sees while a run goes: a banner (the procedure, the simulators, the
mounting recorded), one line per step start and end with the simulated and wall time, progress
(bars on a terminal; a line at most every 10 s otherwise), and the end (labkit.ui.end): the
status, the table's read-back and the data quality the moment the safe stop is confirmed, then
"calibrating <session> ..." with its progress, the result and its verdict, and the session path
as the last line.

Output never wraps mid-phrase and never fails the run (labkit.ui.console): a stream that cannot
be written any more is left alone, and what it would have shown goes to the session's event log.
"""
from __future__ import annotations

import collections
import contextlib
import json
import sys
import threading
import time
from pathlib import Path

from rich.progress import (BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)
from rich.text import Text

from labkit.ui.console import GuardedStream, Spill, plain_console
from labkit.ui.end import EndSummary

NON_TTY_PROGRESS_S = 10.0      # at most one progress line this often (wall seconds) off a terminal
TICK_S = 0.5                   # how often the ticker prints queued lines and looks at the step
_LEVELS = {"bold red": "error", "bold white on red": "error", "yellow": "warning"}


class RunUI:
    """The run's console: the log on stderr, the end on stdout (on stderr with `json_out`, when
    stdout takes the JSON summary). Engine hooks: banner, attach, log, signal, start_step,
    advance, end_step, live; the runner's: spill_to, end_part, calibrating; the command's: end.
    Every line is plain text (no markup); log lines are stamped with the wall time since labkit
    started and the run's own (simulated) time."""

    def __init__(self, quiet: bool = False, stream=None, wall=time.monotonic, out=None,
                 json_out: bool = False):
        self._streams: list[GuardedStream] = []
        self.err = plain_console(self._guard(stream or sys.stderr, "stderr"))
        self.json_out = json_out
        self._json_stream = None
        if json_out:
            self.end_console = self.err
            self._json_stream = self._guard(out or sys.stdout, "stdout")
        else:
            self.end_console = plain_console(self._guard(out or sys.stdout, "stdout"))
        self.quiet = quiet
        self.tty = self.err.is_terminal
        self._wall = wall
        self._progress: Progress | None = None
        self._t0_wall = wall()
        self._clock = None
        self._t0_run = 0.0
        self._run_end_s: float | None = None     # the run's time when its end was first said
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
        self._spill = Spill()
        self._said: set[str] = set()      # end lines already printed

    # -- plumbing -----------------------------------------------------------------------------
    def _guard(self, stream, name: str) -> GuardedStream:
        g = GuardedStream(stream, name, self._lost)
        self._streams.append(g)
        return g

    def _lost(self, stream: GuardedStream) -> None:
        # Called inside the failed write (rich's lock held): only note it.
        self._spill.add(self._run_time(), "warning",
                        f"{stream.name} could not be written ({stream.lost}) from here on; what "
                        f"the console would have shown there follows in this log")

    @property
    def lost(self) -> dict:
        """stream name -> why it could not be written (none: every line was shown)."""
        return {s.name: s.lost for s in self._streams if s.lost is not None}

    def spill_to(self, add_event) -> None:
        """The session is open: lines the console cannot show are written with add_event(t_s,
        level, message) from now on (and the ones kept so far first)."""
        self._spill.open_to(add_event)

    def _emit(self, text: str, style=None, console=None, spill: bool | str = True) -> None:
        """One line. spill: the line is not in the event log already (log lines are); a text:
        what of it goes there (a line without its stamp: the event has its time)."""
        console = console or self.err
        stream = console.file
        if stream.lost is None:
            try:
                console.print(Text(text, style=style))
            except Exception:  # noqa: BLE001 - rendering, not writing: never the run's end
                pass
        if stream.lost is not None and spill:
            level = _LEVELS.get(style or "", "info")
            for ln in (spill if isinstance(spill, str) else text).splitlines() or [""]:
                self._spill.add(self._run_time(), level, ln)

    def _run_time(self) -> float:
        if self._run_end_s is not None:
            return self._run_end_s
        try:
            return self._run_s() or 0.0
        except Exception:  # noqa: BLE001 - a closed clock
            return 0.0

    def _drain(self) -> None:
        while True:
            try:
                text, style, bare = self._pending.popleft()
            except IndexError:
                return
            self._emit(text, style, spill=bare)

    def _print(self, text: str, style=None, spill: bool | str = True) -> None:
        self._drain()                 # a signal's line goes before whatever follows it
        self._emit(text, style, spill=spill)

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
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join(timeout=2.0)
        self._drain()

    def _stamp(self) -> str:
        wall = self._wall() - self._t0_wall
        run = self._run_s()
        return f"{time.strftime('%H:%M:%S')} [wall {wall:7.1f} s" + \
            (f", run {run:8.1f} s]" if run is not None else "]")

    def _run_s(self) -> float | None:
        return self._clock.now() - self._t0_run if self._clock is not None else None

    def _line(self, text: str, style=None, spill: bool = True) -> None:
        self._last_line_wall = self._wall()
        self._print(f"{self._stamp()} {text}", style, text.strip() if spill else False)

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
        mounting = getattr(prep, "mounting", None)
        source = getattr(prep, "mounting_source", "--mounting")
        if mounting is not None:
            if source == "--mounting":
                self._print(f"mounting {mounting} (--mounting)")
            else:
                whose = "the station's default (mounting.default_id)" if source.startswith(
                    "station") else "the default"
                self._print(f"mounting {mounting}: {whose}, as no --mounting was given; give "
                            "each remounting of the unit its own id (--mounting ID)", "yellow")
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
        """A line the engine has written to the session's event log already."""
        if self.quiet and level == "info":
            return
        self._line(message, {"warning": "yellow", "error": "bold red"}.get(level), spill=False)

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
        self._pending.append((f"{self._stamp()} {text}", "yellow", text))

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
                self._show_bars(step, done_s, min(done_s, step.expected_s))
                return
            if self.quiet or self._wall() - self._last_line_wall < NON_TTY_PROGRESS_S:
                return
            self._last_line_wall = self._wall()     # claimed here: the ticker and the engine race
        self._line(f"  step {step.index + 1}/{self._steps_total} {step.kind}: "
                   f"{_progress_text(done_s, step.expected_s, step.worst_s)}", spill=False)

    def _show_bars(self, step, done_s: float, shown_s: float, note: str = "") -> None:
        p = self._progress
        p.update(self._step_task, completed=shown_s,
                 done=f"{done_s:6.1f}/{step.expected_s:.0f} s{note}")
        p.update(self._overall, completed=self._before_s + shown_s,
                 done=f"{self._before_s + shown_s:6.1f}/{self._total_s:.0f} s{note}")

    def end_step(self, step, early: bool = False) -> None:
        """early: a stop request or a fault ended the step before its work was done; its bar
        stays where the step stopped."""
        with self._lock:
            self._step = None
            took = self._clock.now() - self._step_t0 if self._clock is not None else None
            if self._progress is not None:
                done = took if took is not None else 0.0
                shown = min(done, step.expected_s) if early else step.expected_s
                self._show_bars(step, done, shown, " (stopped)" if early else "")
            self._before_s += step.expected_s
        if not self.quiet:
            if early and took is not None:
                pct = f", {100 * took / step.expected_s:.0f} % of its {step.expected_s:.0f} s" \
                    if step.expected_s > 0 else ""
                self._line(f"  step {step.index + 1}/{self._steps_total} {step.kind} ended "
                           f"early after {took:.1f} s{pct}")
            else:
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
            try:
                self._progress.start()
            except Exception:  # noqa: BLE001 - no bars, the run goes on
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
                except Exception:  # noqa: BLE001
                    pass

    # -- the end ------------------------------------------------------------------------------
    def end_part(self, result) -> None:
        """Every end line known now and not printed yet, in order, but the session path: the
        status, the read-back and the data quality the moment the safe stop is confirmed; an
        error on the way out; the calibration once it is done."""
        self.close()
        if self._run_end_s is None:
            self._run_end_s = self._run_time()
        for text, style in EndSummary.of(result).lines()[:-1]:
            self._end_line(text, style)

    def _end_line(self, text: str, style=None) -> None:
        if text not in self._said:
            self._said.add(text)
            self._end_emit(text, style)

    def _end_emit(self, text: str, style=None) -> None:
        self._drain()                 # a signal's line (stderr) before what follows it
        self._emit(text, style, console=self.end_console)

    @contextlib.contextmanager
    def calibrating(self, result):
        """Around the end-of-run calibration: "calibrating <session> ...", then its progress
        (a spinner on a terminal; off one, the calibration's own lines and one every
        NON_TTY_PROGRESS_S). Yields the callback the calibration reports through."""
        self.end_part(result)
        name = Path(result.path).name
        self._end_emit(f"calibrating {name} ...")
        t0 = self._wall()
        last = [t0]

        def say(text: str) -> None:
            if self.quiet:
                return
            head = f"calibrating {name}: "
            last[0] = self._wall()
            self._end_emit("  " + (text[len(head):] if text.startswith(head) else text))

        bar = None
        if self.end_console.is_terminal and not self.quiet:
            bar = Progress(SpinnerColumn(), TextColumn("calibrating"), TimeElapsedColumn(),
                           console=self.end_console, transient=True)
            bar.add_task("", total=None)
            try:
                bar.start()
            except Exception:  # noqa: BLE001
                bar = None
        stop = threading.Event()

        def tick() -> None:
            while not stop.wait(TICK_S):
                if self._wall() - last[0] >= NON_TTY_PROGRESS_S:
                    say(f"still calibrating: {self._wall() - t0:.0f} s")

        ticker = None
        if bar is None and not self.quiet:
            ticker = threading.Thread(target=tick, name="ui-calibrating", daemon=True)
            ticker.start()
        try:
            yield say
        finally:
            stop.set()
            if ticker is not None:
                ticker.join(timeout=2.0)
            if bar is not None:
                try:
                    bar.stop()
                except Exception:  # noqa: BLE001
                    pass

    def end(self, result) -> None:
        """The rest of the end and the session path, last; the JSON summary with `json_out`;
        then what the console could not show since the session closed goes into it."""
        self.end_part(result)
        summary = EndSummary.of(result)
        self._end_emit(summary.lines()[-1][0])
        if self._json_stream is not None:
            self._json_stream.write(json.dumps(summary.to_json_dict()) + "\n")
            self._json_stream.flush()
        rows = self._spill.take()
        if rows and result.path is not None and not getattr(result, "hdf5_write_failed", False):
            from labkit.procedure.run_session import append_events
            append_events(result.path, rows)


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
