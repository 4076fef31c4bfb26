"""What the technician sees while a run goes: a banner, one line per step start and end with the
simulated and wall time, progress (bars on a terminal; a line at most every 10 s otherwise), and
at the end, always and in this order: the run status, the table's state read back, the data
quality, and the session path as the last line.

Output never wraps mid-phrase and never fails the run: a closed terminal (SIGHUP) makes writes
fail, and they are dropped.
"""
from __future__ import annotations

import contextlib
import sys
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.text import Text

NON_TTY_PROGRESS_S = 10.0


def _console(stream) -> Console:
    # A console that never wraps: a log line is one line whatever the terminal width.
    return Console(file=stream, highlight=False, soft_wrap=True, emoji=False)


class RunUI:
    def __init__(self, quiet: bool = False, stream=None):
        self.stream = stream or sys.stderr
        self.err = _console(self.stream)
        self.quiet = quiet
        self.tty = self.err.is_terminal
        self._progress: Progress | None = None
        self._t0_wall = time.monotonic()
        self._clock = None
        self._steps_total = 0
        self._overall = self._step_task = None
        self._last_line_wall = 0.0
        self._before_s = 0.0
        self._total_s = 1.0

    # -- plumbing -----------------------------------------------------------------------------
    def _print(self, *parts, style=None) -> None:
        try:
            self.err.print(*parts, style=style)
        except (OSError, ValueError):
            pass                      # the terminal is gone (SIGHUP): the session keeps the log

    def _stamp(self) -> str:
        wall = time.monotonic() - self._t0_wall
        sim = self._clock.now() if self._clock is not None else None
        return f"{time.strftime('%H:%M:%S')} [wall {wall:7.1f} s" + \
            (f", run {sim - self._t0_run:8.1f} s]" if sim is not None else "]")

    # -- run hooks ----------------------------------------------------------------------------
    def banner(self, station, prep, sims) -> None:
        plan = prep.plan
        self._steps_total = len(plan.steps)
        self._total_s = max(plan.total_duration_s, 1e-9)
        proc = prep.procedure
        self._print(f"procedure {plan.name}: {proc.path} ({proc.source}, sha256 {proc.sha256[:12]})")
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
                     if sims.virtual else f"simulated clock x{sims.speed:g} wall time")
            self._print(Text("SIMULATED RUN: " + ", ".join(what) + f"; {clock}; the session is "
                             "flagged simulated", style="bold yellow"))

    def attach(self, clock, t0_s: float) -> None:
        self._clock, self._t0_run = clock, t0_s

    def log(self, message: str, level: str = "info") -> None:
        if self.quiet and level == "info":
            return
        style = {"warning": "yellow", "error": "bold red"}.get(level)
        self._print(Text(f"{self._stamp()} {message}", style=style))

    def signal(self, reason: str, first: bool, running: bool) -> None:
        if not running:
            self._print(Text(f"{reason}: the run will not start", style="yellow"))
        elif first:
            self._print(Text(f"{reason}: ending after this step's data is saved, then the table "
                             "goes to its safe state (press Ctrl-C again to go straight there)",
                             style="yellow"))
        else:
            self._print(Text(f"{reason}: going straight to the safe state", style="yellow"))

    def start_step(self, step) -> None:
        if self._progress is not None:
            if self._step_task is not None:
                self._progress.remove_task(self._step_task)
            self._step_task = self._progress.add_task(
                f"  {step.index + 1}/{self._steps_total} {step.kind}",
                total=max(step.expected_s, 1e-9), done="")
        self._last_line_wall = time.monotonic()

    def advance(self, step, done_s: float) -> None:
        if self._progress is not None:
            self._progress.update(self._step_task, completed=done_s,
                                  done=f"{done_s:6.1f}/{step.expected_s:.0f} s")
            self._progress.update(self._overall, completed=self._before_s + done_s,
                                  done=f"{self._before_s + done_s:6.1f}/{self._total_s:.0f} s")
        elif not self.quiet and time.monotonic() - self._last_line_wall >= NON_TTY_PROGRESS_S:
            self._last_line_wall = time.monotonic()
            self._print(f"{self._stamp()}   step {step.index + 1} {step.kind}: {done_s:.0f} of "
                        f"{step.expected_s:.0f} s ({100 * done_s / max(step.expected_s, 1e-9):.0f} %)")

    def end_step(self, step) -> None:
        self._before_s += step.expected_s
        if self._progress is not None:
            self._progress.update(self._step_task, completed=step.expected_s)
            self._progress.update(self._overall, completed=self._before_s,
                                  done=f"{self._before_s:6.1f}/{self._total_s:.0f} s")
        elif not self.quiet:
            self._print(f"{self._stamp()}   step {step.index + 1} {step.kind} done")

    @contextlib.contextmanager
    def live(self):
        if self.quiet or not self.tty:
            yield
            return
        self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                  TextColumn("{task.fields[done]}"), TimeRemainingColumn(),
                                  console=self.err, transient=False)
        self._overall = self._progress.add_task("procedure", total=self._total_s, done="")
        try:
            with self._progress:
                yield
        except OSError:
            yield
        finally:
            self._progress = None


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
    if result.found_live:
        out.append((f"note: the table was found live at start ({result.found_live}) and made "
                    f"safe first", "yellow"))
    q = result.quality
    if q:
        loss = q.get("loss_fraction")
        out.append((f"data quality: {q.get('samples', 0)} samples, "
                    f"{q.get('recorded_in_segments', 0)} of {q.get('expected_in_segments', 0)} "
                    f"expected in records ({'n/a' if loss is None else f'{100 * loss:.2f} % lost'}), "
                    f"{q.get('bad_packets', 0)} bad packets, timing: "
                    f"{q.get('timing_backward', 0)} backward, {q.get('timing_gaps', 0)} gaps, "
                    f"{q.get('timing_duplicates', 0)} duplicates, longest interval "
                    f"{1e3 * q.get('timing_longest_interval_s', 0.0):.1f} ms",
                    "yellow" if q.get("timing_faults") or q.get("bad_packets") else None))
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
        console.print(Text(text, style=style) if style else text)
    except (OSError, ValueError):
        pass
