"""What the technician sees during a run and at its end, through the command line: with stdout
and stderr as pipes (not a terminal) and under a pseudo-terminal (bars, a real Ctrl-C)."""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from conftest import PROCEDURES
from test_run_e2e import check_shipped_session
from labkit.procedure.resolve import shipped_dir
from labkit.session.store import SessionStore
from labkit.ui import NON_TTY_PROGRESS_S, RunUI, end_lines

STAMP = r"\d\d:\d\d:\d\d \[wall +(?P<wall>\d+\.\d) s, run +(?P<run>\d+\.\d) s\]"
START = re.compile(STAMP + r" step (?P<i>\d+)/(?P<n>\d+) \(line \d+\): ")
END = re.compile(STAMP + r"   step (?P<i>\d+)/(?P<n>\d+) \w+ ended after \d+\.\d s$")
PROGRESS = re.compile(STAMP + r"   step \d+/\d+ \w+: \d+ (of \d+ s|s, longer)")
ANY_STAMPED = re.compile(STAMP)
DEVELOPER = re.compile(r"\b[\w/.-]+\.py:\d+")       # file.py:109, a logging or warnings format
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def env(columns: int) -> dict:
    e = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": str(columns)}
    for k in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE"):
        e.pop(k, None)
    return e


def short_copy(tmp: Path, name: str, warmup_s: int, record_s: int) -> Path:
    text = (PROCEDURES / f"{name}.yaml").read_text()
    text = text.replace("warmup: {duration_s: 30}", f"warmup: {{duration_s: {warmup_s}}}")
    text = re.sub(r"record: \{duration_s: \d+", f"record: {{duration_s: {record_s}", text)
    path = tmp / f"{name}_short.yaml"
    path.write_text(text)
    return path


def end_block_ok(lines: list[str], status: str) -> None:
    """The last four lines of every run, in order."""
    assert len(lines) >= 4, lines
    assert lines[-4].startswith(f"status: {status} ("), lines
    assert lines[-3] == "table safe: all axes off, interlocks open (read back)", lines
    assert lines[-2].startswith("data quality: ") and " backward, " in lines[-2], lines
    assert lines[-1].endswith(".h5"), lines


# ------------------------------------------------------------------------- not a terminal

@pytest.fixture(scope="module")
def piped(tmp_path_factory):
    """The shipped static_20hz, by the name a technician types, from a folder that is not the
    repository, on an 80-column console, stdout and stderr as pipes."""
    cwd = tmp_path_factory.mktemp("elsewhere")
    proc = subprocess.run([sys.executable, "-m", "labkit", "run", "static_20hz.yaml", "--seed", "11",
                           "--no-calibrate"], capture_output=True, text=True, timeout=300, cwd=cwd,
                          env=env(80))
    return SimpleNamespace(proc=proc, cwd=cwd, out=proc.stdout.splitlines(),
                           err=proc.stderr.splitlines())


def test_a_shipped_procedure_runs_by_name_from_any_folder(piped):
    assert piped.proc.returncode == 0, piped.proc.stdout + piped.proc.stderr
    session = piped.cwd / piped.out[-1]
    check_shipped_session(session, "static_20hz")       # test_run_e2e's checks, on this run
    meta = SessionStore.open(session).meta["metadata"]
    shipped = shipped_dir() / "static_20hz.yaml"
    assert Path(meta["procedure_path"]) == shipped
    assert meta["procedure_source"] == "shipped with labkit"
    assert meta["procedure_sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert piped.err[0].startswith(f"procedure static_20hz: {shipped} (shipped with labkit, sha256 "
                                   f"{meta['procedure_sha256'][:12]})")


def test_every_step_has_a_start_and_an_end_line_with_both_times(piped):
    starts = {int(m["i"]): k for k, ln in enumerate(piped.err) if (m := START.match(ln))}
    ends = {int(m["i"]): k for k, ln in enumerate(piped.err) if (m := END.match(ln))}
    assert sorted(starts) == sorted(ends) == list(range(1, 8)), piped.err
    assert all(starts[i] < ends[i] < starts.get(i + 1, len(piped.err)) for i in starts)
    runs = [float(m["run"]) for ln in piped.err if (m := ANY_STAMPED.match(ln))]
    walls = [float(m["wall"]) for ln in piped.err if (m := ANY_STAMPED.match(ln))]
    assert runs == sorted(runs) and walls == sorted(walls)
    assert runs[-1] >= 630.0                     # 30 s warm-up and 600 s record of run time


def test_nothing_is_wrapped_at_80_columns(piped):
    move = [ln for ln in piped.err if "move outer to 0 deg, middle to 0 deg, inner to 0 deg" in ln]
    assert len(move) == 1 and len(move[0]) > 80
    assert all(ANY_STAMPED.match(ln) or ln.startswith(("procedure ", "mounting ", "SIMULATED RUN"))
               for ln in piped.err), piped.err   # every line whole: none is a wrapped tail


def test_a_run_without_mounting_says_it_records_the_default(piped):
    assert piped.err[1].startswith("mounting M1: the default, as no --mounting was given")
    meta = SessionStore.open(piped.cwd / piped.out[-1]).meta["metadata"]
    assert meta["mounting_id"] == "M1" and meta["mounting_source"] == "default"


def test_no_developer_formats_and_no_escape_codes_off_a_terminal(piped):
    text = piped.proc.stdout + piped.proc.stderr
    assert not DEVELOPER.search(text) and not ANSI.search(text) and "Traceback" not in text


def test_the_end_says_status_table_quality_then_the_path(piped):
    assert len(piped.out) == 4, piped.out
    end_block_ok(piped.out, "completed")
    assert piped.out[-4] == "status: completed (all steps done)"
    # static_20hz at the default speed (virtual time): no backward time, no gap
    assert "timing: 0 backward, 0 gaps, 0 duplicates" in piped.out[-2]


def test_the_timing_counters_are_stored_and_shown_by_info(piped):
    session = piped.cwd / piped.out[-1]
    timing = SessionStore.open(session).timing
    assert timing["backward"] == timing["gaps"] == timing["duplicates"] == 0
    assert timing["samples"] >= 12_600
    info = subprocess.run([sys.executable, "-m", "labkit", "info", session], capture_output=True,
                          text=True, timeout=60, env=env(80))
    assert "timing     0 backward, 0 gaps, 0 duplicates, longest interval" in info.stdout


def test_progress_lines_come_only_after_10_s_of_silence(piped):
    """Whatever the machine's speed: each progress line follows at least 10 s of wall time
    without a line (stamps have 0.1 s resolution)."""
    walls = [(float(m["wall"]), bool(PROGRESS.match(ln)))
             for ln in piped.err if (m := ANY_STAMPED.match(ln))]
    for (w0, _), (w1, progress) in zip(walls, walls[1:]):
        if progress:
            assert w1 - w0 >= NON_TTY_PROGRESS_S - 0.1


# ------------------------------------------------------------------------- a terminal

def run_in_pty(args, cwd, columns=80, interrupt_when=None, interrupts=2, timeout_s=240):
    """Run labkit on a pseudo-terminal that is its controlling terminal; when `interrupt_when`
    appears in the output, type Ctrl-C `interrupts` times (the line discipline sends SIGINT to
    the foreground process group, as a keyboard does)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    p = subprocess.Popen([sys.executable, "-m", "labkit", *map(str, args)], stdin=slave,
                         stdout=slave, stderr=slave, cwd=cwd, env={**env(columns), "TERM": "xterm"},
                         start_new_session=True,
                         preexec_fn=lambda: fcntl.ioctl(0, termios.TIOCSCTTY, 0))
    os.close(slave)
    out, sent = b"", 0
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:
                    break                                   # the child closed the terminal
                if not chunk:
                    break
                out += chunk
            elif p.poll() is not None:
                break
            if interrupt_when and sent < interrupts and interrupt_when in ANSI.sub("", out.decode(
                    "utf-8", "replace")):
                os.write(master, b"\x03")
                sent += 1
                time.sleep(0.05)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=30)
        os.close(master)
    text = ANSI.sub("", out.decode("utf-8", "replace"))
    lines = [seg for ln in text.replace("\r\n", "\n").split("\n")
             for seg in [ln.split("\r")[-1].strip()] if seg]
    return p.returncode, out, lines


def test_on_a_terminal_bars_then_the_end_block(tmp_path):
    proc = short_copy(tmp_path, "static_20hz", warmup_s=2, record_s=30)
    rc, raw, lines = run_in_pty(["run", proc, "--seed", "3", "--no-calibrate"], cwd=tmp_path)
    assert rc == 0, b"".join(raw.splitlines()[-20:])
    assert "\u2501".encode() in raw                     # rich's bar glyph: the live display ran
    end_block_ok(lines, "completed")
    assert (tmp_path / lines[-1]).exists()
    text = "\n".join(lines)
    assert not DEVELOPER.search(text) and "Traceback" not in text
    for i in range(1, 8):
        assert any(START.match(ln) and START.match(ln)["i"] == str(i) for ln in lines), i


def test_a_double_ctrl_c_still_ends_with_the_table_and_the_path(tmp_path):
    proc = short_copy(tmp_path, "static_20hz", warmup_s=2, record_s=600)
    rc, raw, lines = run_in_pty(["run", proc, "--seed", "4", "--no-calibrate"], cwd=tmp_path,
                                interrupt_when="record 'static' for 600 s")
    assert rc == 1, lines[-10:]
    end_block_ok(lines, "interrupted")
    assert "operator interrupt (Ctrl-C)" in lines[-4]
    assert any("stopping; what was recorded is kept" in ln for ln in lines)
    s = SessionStore.open(tmp_path / lines[-1])
    assert s.status == "interrupted" and s.end["safe_stop"]["confirmed"]
    record = [g for g in s.segments if g.kind == "static"]
    assert len(record) == 1 and record[0].t_end_s - record[0].t_start_s < 600


# ------------------------------------------------------------------------- a pipeline, Ctrl-C

def wait_for_record(out_dir: Path, timeout_s: float = 120.0) -> Path:
    """The live session, once its record step has begun (read as `labkit watch` would)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for path in out_dir.glob("*.h5"):
            try:
                if any(e.message.startswith("step 5/7 (line") for e in SessionStore.open(path).events):
                    return path
            except Exception:  # noqa: BLE001 - a file being created or flushed: look again
                pass
        time.sleep(0.2)
    raise AssertionError(f"no record started in {out_dir}")


@pytest.fixture(scope="module")
def pipelines(tmp_path_factory):
    """`labkit run static_20hz 2>&1 | tee run.log` and `... | head -1`, each pipeline in a
    process group of its own as a shell's job is; once the record has begun, SIGINT to the
    group, as Ctrl-C on a terminal sends it: tee dies of it, head has gone after its line."""
    runs = {}
    for name, reader in (("tee", ["tee", "run.log"]), ("head", ["head", "-1"])):
        tmp = tmp_path_factory.mktemp(name)
        proc = short_copy(tmp, "static_20hz", warmup_s=5, record_s=600)
        labkit = subprocess.Popen([sys.executable, "-m", "labkit", "run", str(proc), "--seed", "8",
                                   "--out", "s"], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, cwd=tmp, env=env(80),
                                  preexec_fn=os.setpgrp)
        with open(tmp / "reader.out", "wb") as sink:
            other = subprocess.Popen(reader, stdin=labkit.stdout, stdout=sink, cwd=tmp,
                                     preexec_fn=lambda pg=labkit.pid: os.setpgid(0, pg))
        labkit.stdout.close()
        try:
            session = wait_for_record(tmp / "s")
            os.killpg(labkit.pid, signal.SIGINT)
            rc = labkit.wait(timeout=240)
            other.wait(timeout=30)
        finally:
            for p in (labkit, other):
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=30)
        runs[name] = SimpleNamespace(rc=rc, reader_rc=other.returncode, tmp=tmp,
                                     session=SessionStore.open(session))
    return runs


@pytest.mark.parametrize("name", ["tee", "head"])
def test_a_pipeline_s_ctrl_c_still_ends_the_run_safely_and_closes_its_session(pipelines, name):
    r = pipelines[name]
    assert r.reader_rc == (-signal.SIGINT if name == "tee" else 0)   # the reader is gone
    assert r.rc == 1
    s = r.session
    assert s.status == "interrupted" and s.end["reason"] == "operator interrupt (Ctrl-C)"
    assert s.end["safe_stop"]["confirmed"] and s.sidecars == {}     # the guardian had no part
    assert s.clock_model is not None and s.clock_model["tick_s"] > 0   # the recorder's end ran
    said = [e.message for e in s.events]
    lost = [m for m in said if m.startswith("console: std") and "could not be written" in m]
    assert lost and "Broken pipe" in lost[0]
    assert said[-4:] == ["console: status: interrupted (operator interrupt (Ctrl-C))",
                         "console: table safe: all axes off, interlocks open (read back)",
                         said[-2], f"console: s/{s.path.name}"]
    assert said[-2].startswith("console: data quality: ")
    assert any(m.startswith("console: step 5/7 record ended early after ") for m in said)


def test_what_the_pipeline_showed_before_it_broke_is_whole(pipelines):
    first = (pipelines["head"].tmp / "reader.out").read_text().splitlines()
    assert len(first) == 1 and first[0].startswith("procedure static_20hz: ")
    log = (pipelines["tee"].tmp / "run.log").read_text()
    assert "record 'static' for 600 s" in log and "Traceback" not in log


# ------------------------------------------------------------------------- the console itself

class FakeClock:
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t


def step(index=4, kind="record", expected_s=600.0, worst_s=601.0):
    return SimpleNamespace(index=index, kind=kind, expected_s=expected_s, worst_s=worst_s)


def ui_off_a_terminal():
    wall = [0.0]
    stream = io.StringIO()
    ui = RunUI(stream=stream, wall=lambda: wall[0])
    clock = FakeClock()
    ui.attach(clock, 0.0)
    ui._steps_total = 7
    return ui, stream, wall, clock


def test_progress_off_a_terminal_is_one_line_per_10_s():
    ui, stream, wall, clock = ui_off_a_terminal()
    st = step()
    ui.start_step(st)
    for k in range(1, 601):                  # the engine reports every 0.1 s of wall time
        wall[0] = clock.t = k / 10
        ui.advance(st, clock.t)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 6 and all(PROGRESS.match(ln) for ln in lines), lines
    assert lines[0].endswith("step 5/7 record: 10 of 600 s (2 %)")
    assert lines[-1].endswith("step 5/7 record: 60 of 600 s (10 %)")


def test_the_ticker_and_the_engine_never_print_the_same_progress_twice():
    ui, stream, wall, clock = ui_off_a_terminal()
    st = step()
    ui.start_step(st)
    wall[0] = clock.t = 10.0
    go = threading.Barrier(8)

    def report():
        go.wait()
        for _ in range(50):
            ui.advance(st, 10.0)

    threads = [threading.Thread(target=report) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(stream.getvalue().splitlines()) == 1


def test_a_step_that_waits_in_a_driver_still_shows_progress():
    """A move waits inside the table driver, not in the engine's loop: the live display's
    ticker reports it from the clock."""
    ui, stream, wall, clock = ui_off_a_terminal()
    st = step(index=1, kind="position", expected_s=20.0, worst_s=31.0)
    with ui.live():
        ui.start_step(st)
        clock.t = 12.0                        # the clock first: the ticker reads the wall
        wall[0] = 12.0
        deadline = time.monotonic() + 20
        while "position: 12 of 20 s" not in stream.getvalue() and time.monotonic() < deadline:
            time.sleep(0.05)
        clock.t = 25.0
        wall[0] = 25.0
        while "longer than" not in stream.getvalue() and time.monotonic() < deadline:
            time.sleep(0.05)
        ui.end_step(st)
    lines = stream.getvalue().splitlines()
    assert lines[0].endswith("step 2/7 position: 12 of 20 s (60 %)"), lines
    assert lines[1].endswith("step 2/7 position: 25 s, longer than the expected 20 s (at most 31 s)")
    assert lines[2].endswith("step 2/7 position ended after 25.0 s")


@pytest.mark.parametrize("first, ended, says", [
    (True, False, "stopping; what was recorded is kept, then the table goes to its safe state"),
    (False, False, "going straight to the safe state"),
    (True, True, "the procedure has ended and the table's safe stop has run"),
])
def test_what_a_signal_is_said_to_do(first, ended, says):
    ui, stream, _, _ = ui_off_a_terminal()
    ui._ended = ended
    ui.signal("operator interrupt (Ctrl-C)", first=first, running=True)
    ui.close()
    assert says in stream.getvalue() and stream.getvalue().count("safe state") <= 2


@pytest.mark.parametrize("ended", [False, True])
def test_a_repeated_signal_is_not_said_twice(ended):
    ui, stream, _, _ = ui_off_a_terminal()
    ui._ended = ended
    ui.signal("operator interrupt (Ctrl-C) twice: straight to the safe state", first=False,
              running=True)
    ui.close()
    assert stream.getvalue().count("straight to the safe state") == (0 if ended else 1)


def test_a_signal_s_line_is_queued_and_comes_before_the_next_line():
    """The handler may have interrupted a print: it must not print itself (a re-entered print
    repeats the interrupted line), and its line must not come after what follows it."""
    ui, stream, _, _ = ui_off_a_terminal()
    ui.signal("operator interrupt (Ctrl-C)", first=True, running=True)
    assert stream.getvalue() == ""
    ui.log("segment 'static' (static): 12.0 s, 240 samples")
    lines = stream.getvalue().splitlines()
    assert "operator interrupt (Ctrl-C): stopping" in lines[0] and "segment" in lines[1]


def result(**kw):
    base = dict(status="aborted", reason="check failed", table_safe=True,
                table_state="all axes off, interlocks open", found_live=None, quality={},
                error=None, calibration_error=None, path=Path("s.h5"))
    return SimpleNamespace(**{**base, **kw})


def test_an_unconfirmed_table_is_the_alarm_and_the_path_stays_last():
    lines = [text for text, _ in end_lines(result(table_safe=False, table_state="inner axis "
                                                  "interlock closed", error="boom"))]
    assert lines[0] == "status: aborted (check failed)"
    assert lines[1].startswith("TABLE NOT CONFIRMED SAFE: inner axis interlock closed")
    assert lines[-1] == "s.h5"


def test_no_session_is_said_in_the_path_s_place():
    lines = [text for text, _ in end_lines(result(path=None, table_safe=None))]
    assert lines == ["status: aborted (check failed)", "table: never commanded by this run",
                     "no session file was written"]


# ------------------------------------------------------------------------- a console that breaks

class Broken(io.StringIO):
    """A stream whose reader has gone: every write and flush fails as `error` says."""

    def __init__(self, error=None, after: int = 0):
        super().__init__()
        self.error = BrokenPipeError(32, "Broken pipe") if error is None else error
        self.after = after

    def write(self, text):
        if self.after <= 0:
            raise self.error
        self.after -= 1
        return super().write(text)

    def flush(self):
        if self.after <= 0:
            raise self.error


def events_sink():
    rows = []
    return rows, lambda t, level, message: rows.append((t, level, message))


@pytest.mark.parametrize("error", [BrokenPipeError(32, "Broken pipe"),
                                   OSError(5, "Input/output error"), ValueError("closed file")])
def test_a_stream_that_fails_is_caught_once_and_the_rest_goes_to_the_event_log(error):
    """rich reacts to a broken pipe with SystemExit (and /dev/null over stdout); the run's
    console never lets it see one. What the console could not show goes to the event log, the
    lines already there (the engine's log) once only."""
    err, out = Broken(error, after=1), Broken(error)
    ui = RunUI(stream=err, out=out, wall=lambda: 0.0)
    rows, sink = events_sink()
    ui.spill_to(sink)
    clock = FakeClock()
    ui.attach(clock, 0.0)
    ui._steps_total = 7
    ui.notice("shown")                           # the one write the stream takes
    ui.log("segment 'static' (static): 12.0 s, 240 samples")    # an event already: not again
    st = step()
    ui.start_step(st)
    clock.t = 12.0
    ui.end_step(st, early=True)
    ui.signal("operator interrupt (Ctrl-C)", first=True, running=True)
    ui.end(result(status="interrupted", reason="operator interrupt (Ctrl-C)"))
    assert err.getvalue() == "shown\n"
    said = [m for _, _, m in rows]
    why = "Broken pipe" if isinstance(error, BrokenPipeError) else (
        "Input/output error" if isinstance(error, OSError) else "closed")
    assert said[0] == (f"console: stderr could not be written ({why}) from here on; what the "
                       "console would have shown there follows in this log")
    assert "console: step 5/7 record ended early after 12.0 s, 2 % of its 600 s" in said
    assert any(m.startswith("console: operator interrupt (Ctrl-C): stopping") for m in said)
    assert not any("segment 'static'" in m for m in said)
    tail = said[said.index(f"console: stdout could not be written ({why}) from here on; what "
                           "the console would have shown there follows in this log"):]
    assert tail[1:] == ["console: status: interrupted (operator interrupt (Ctrl-C))",
                        "console: table safe: all axes off, interlocks open (read back)",
                        "console: s.h5"]
    assert ui.lost == {"stderr": why, "stdout": why}


def test_a_full_disk_under_stdout_leaves_the_end_in_the_closed_session(tmp_path):
    """`labkit run ... > file` on a disk that fills: the end block cannot be written; after the
    session is closed, it goes into the file's event log, each line once, in order."""
    from test_session_writer import new_writer

    w = new_writer(tmp_path)
    w.add_event(1.0, "info", "end: completed: all steps done")
    w.close("completed", "all steps done")
    full = open("/dev/full", "w")
    ui = RunUI(stream=io.StringIO(), out=full, wall=lambda: 0.0)
    ui.spill_to(lambda *row: (_ for _ in ()).throw(OSError("closed")))   # the writer's closed
    ui.end(result(status="completed", reason="all steps done", path=w.path))
    with contextlib.suppress(OSError):
        full.close()                          # what is still buffered: the disk takes nothing
    ev = SessionStore.open(w.path).events
    assert [e.message for e in ev] == [
        "end: completed: all steps done",
        "console: stdout could not be written (No space left on device) from here on; what the "
        "console would have shown there follows in this log",
        "console: status: completed (all steps done)",
        "console: table safe: all axes off, interlocks open (read back)", f"console: {w.path}"]


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_stays_where_its_step_was_stopped():
    """Ctrl-C during a record: its bar, and the procedure's, show how far it got, not 100 %."""
    clock = FakeClock()
    ui = RunUI(stream=Terminal(), out=io.StringIO(), wall=lambda: clock.t)
    ui.attach(clock, 0.0)
    ui._steps_total, ui._total_s = 7, 660.0
    with ui.live():
        first, record = step(index=3, kind="warmup", expected_s=60.0), step()
        ui.start_step(first)
        clock.t = 60.0
        ui.end_step(first)
        ui.start_step(record)
        clock.t = 210.0
        ui.end_step(record, early=True)
        tasks = {t.description.strip(): t for t in ui._progress.tasks}
        assert tasks["5/7 record"].completed == pytest.approx(150.0)
        assert tasks["procedure"].completed == pytest.approx(210.0)
        assert "stopped" in tasks["5/7 record"].fields["done"]


def test_the_mounting_is_said_first_and_whether_it_is_the_default():
    from labkit.core.station import Station
    from labkit.procedure.options import resolve_mounting

    assert resolve_mounting(None, Station()) == ("M1", "default")
    assert resolve_mounting(None, Station.model_validate({"mounting": {"default_id": "M7"}})) \
        == ("M7", "station mounting.default_id")
    assert resolve_mounting("M2", Station.model_validate({"mounting": {"default_id": "M7"}})) \
        == ("M2", "--mounting")
    said = {}
    for source in ("default", "station mounting.default_id", "--mounting"):
        stream = io.StringIO()
        prep = SimpleNamespace(plan=SimpleNamespace(name="p", steps=[1], total_duration_s=1.0),
                               procedure=SimpleNamespace(path="p.yaml", source="path",
                                                         sha256="0" * 64),
                               mounting="M7", mounting_source=source)
        RunUI(stream=stream).banner(None, prep, None)
        said[source] = stream.getvalue().splitlines()[1]
    assert said["default"].startswith("mounting M7: the default, as no --mounting was given")
    assert said["station mounting.default_id"].startswith(
        "mounting M7: the station's default (mounting.default_id), as no --mounting was given")
    assert said["--mounting"] == "mounting M7 (--mounting)"


def test_run_takes_no_mounting_and_lists_its_exit_statuses():
    from labkit.cli import build_parser

    p = build_parser()
    assert p.parse_args(["run", "static_133hz.yaml"]).mounting is None
    run = p._subparsers._group_actions[0].choices["run"]
    text = " ".join(run.format_help().split())
    assert "4 completed and the table safe, but the end-of-run calibration failed" in text
    assert "3 the table is not confirmed safe" in text and "--json" in text


def test_a_report_s_progress_line_is_not_wrapped_off_a_terminal():
    """rich's Console.log wraps at the width (80 off a terminal) even with soft_wrap."""
    from rich.console import Console

    from labkit.report.build import _line_to

    stream = io.StringIO()
    _line_to(Console(file=stream, width=80, soft_wrap=True))("calibrating " + "x" * 150 + ".h5")
    assert stream.getvalue().splitlines() == ["calibrating " + "x" * 150 + ".h5"]
