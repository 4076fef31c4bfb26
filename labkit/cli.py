"""labkit command line. User mistakes print one clear line and exit 2; never a traceback."""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
import warnings

from labkit import __version__
from labkit.core.errors import LabkitError


def _floats_n(n: int, what: str):
    def parse(text: str) -> tuple:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            vals = ()
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {what} comma-separated numbers, got "
                                             f"{text!r}")
        return vals
    return parse


_floats3 = _floats_n(3, "three")
_floats2 = _floats_n(2, "two")


# navigate's model flags: (flag, NavOptions field, help)
_NAV_FLAGS = (
    ("--gps-uere", "gps_uere_m", "slowly varying GPS position error, m per unit DOP"),
    ("--gps-tau", "gps_tau_s", "its correlation time, s"),
    ("--gps-fast", "gps_fast_m", "multipath position error, m per unit DOP"),
    ("--gps-fast-tau", "gps_fast_tau_s", "its correlation time, s"),
    ("--gps-white", "gps_white_m", "white GPS position noise, m per unit DOP"),
    ("--gps-velocity", "gps_velocity_uere_mps", "white GPS velocity noise, m/s per unit DOP"),
    ("--gps-velocity-correlated", "gps_velocity_correlated_mps",
     "correlated GPS velocity error, m/s per unit DOP"),
    ("--gps-velocity-tau", "gps_velocity_tau_s", "its correlation time, s"),
    ("--accel-bias-sigma", "accel_bias_sigma0_mps2",
     "accelerometer bias prior without a calibration, m/s^2"),
    ("--gyro-drift-sigma", "gyro_drift_sigma0_dps", "gyro drift prior without a calibration, "
     "deg/s"),
    ("--gyro-bias-instability", "gyro_bias_instability_dps",
     "gyro bias instability (its random walk), deg/s"),
    ("--accel-bias-instability", "accel_bias_instability_mps2",
     "accelerometer bias instability (its random walk), m/s^2"),
    ("--bias-tau", "bias_correlation_time_s", "the biases' correlation time, s"),
    ("--mount-yaw-sigma", "heading_mount_sigma_deg", "IMU x axis against the car's axis, deg"),
)


def _number(text: str, ok, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v == v and abs(v) != float("inf") and ok(v)):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def _nonneg(text: str) -> float:
    return _number(text, lambda v: 0 <= v <= 45, "degrees in [0, 45]")


def _positive(text: str) -> float:
    return _number(text, lambda v: v > 0, "a number > 0")


def _fraction(text: str) -> float:
    return _number(text, lambda v: 0 < v <= 1, "a fraction in (0, 1]")


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _serial(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a unit serial number, got {text!r}")
    return v


def _date(text: str) -> str:
    from datetime import datetime

    try:
        datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date such as 2026-03-01 (or an ISO time), "
                                         f"got {text!r}") from None
    return text


def _limit(text: str) -> tuple:
    name, _, value = text.partition("=")
    try:
        v = float(value)
    except ValueError:
        v = float("nan")
    if not name or not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected NAME=LIMIT with LIMIT > 0 (e.g. "
                                         f"accel_bias=0.06), got {text!r}")
    return name, v


def _registry_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--registry", metavar="URL", help="registry URL (sqlite:///FILE, "
                   "postgresql://USER@HOST/DB); default: the station's, else "
                   "$LABKIT_HOME/registry.sqlite")
    p.add_argument("--station", help="station file whose 'registry:' key names the registry")
    return p


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive multiple of real time (1 = real "
                                         f"time), got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """A mistake on the command line is one line naming it, not the whole usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} ('{self.prog} --help' lists the options)\n")


def build_parser() -> argparse.ArgumentParser:
    from labkit.core import fleet
    from labkit.watch.launch import DEFAULT_PORT as WATCH_PORT

    reg = _registry_options()
    p = _Parser(prog="labkit", description=(
        "IMU calibration on a three-axis rate table: run procedures, record sessions, "
        "calibrate, report."))
    from labkit.core.gpstime import leap_table_note

    p.add_argument("--version", action="version",
                   version=f"labkit {__version__}; {leap_table_note()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a procedure and record a session")
    r.add_argument("procedure", help="a procedure file, or the name of one in the lab's "
                   "procedure folder or shipped with labkit (`labkit procedures` lists them)")
    r.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    r.add_argument("--imu", help="'sim' or a serial port / pyserial URL (overrides the station)")
    r.add_argument("--table", help="'sim' or a VISA resource (overrides the station)")
    r.add_argument("--gps", help="field procedures (table: none): 'sim' or the receiver's serial "
                   "port / pyserial URL (overrides the station's gps: section)")
    r.add_argument("--scenario", help="field procedures on simulators: the simulated drive, a "
                   "built-in scenario (short, thesis-route; default short) or a scenario YAML file")
    r.add_argument("--mounting", default="M1", help="mounting id recorded in the session")
    r.add_argument("--operator", help="operator name (default: login name)")
    r.add_argument("--out", default="sessions", help="folder for the session file")
    r.add_argument("--speed", type=_speed, help="simulators only: run the simulated clock at this "
                   "multiple of real time (1 = real time). Default: virtual time, as fast as the "
                   "simulators answer, the same data for one seed on any machine")
    r.add_argument("--seed", type=int, help="simulator seed (default: random, recorded)")
    r.add_argument("--no-calibrate", action="store_true", help="do not calibrate at the end")
    r.add_argument("--quiet", action="store_true", help="no progress or log, only results")
    r.add_argument("--sim-fault", action="append", default=[], metavar="KEY=VALUE",
                   help="test aid, simulators only (refused with a real instrument): inject a "
                   "fault, repeatable. Keys: corrupt_byte_rate, drop_byte_rate (per byte), "
                   "link_loss_at_s, close_port_at_s (IMU); interlock_fault_at_s, "
                   "velocity_trip_at_s, axis (table); gps.link_loss_at_s, gps.corrupt_line_rate, "
                   "gps.garbage_rate (GPS receiver). Times are simulator-clock seconds from "
                   "its start; see docs/reliability.md")
    r.add_argument("--watch", action="store_true", help="also start the live view of this run "
                   "(`labkit watch`, a read-only page on 127.0.0.1) in a process of its own, and "
                   "print its address")

    c = sub.add_parser("check", help="validate a procedure and print its plan: every command the "
                       "run will send")
    c.add_argument("procedure", help="a procedure file or name (as for run)")
    c.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    c.add_argument("--scenario", help="field procedures: fit the records to this simulated drive "
                   "(built-in name or scenario file)")

    pr = sub.add_parser("procedures", help="list the procedures labkit finds by name")
    pr.add_argument("--station", help="station file whose procedures_dir is searched first")

    s = sub.add_parser("sim", help="start the simulators (IMU, table, GPS) until Ctrl-C")
    s.add_argument("--speed", type=_speed, default=1.0,
                   help="simulated clock as a multiple of real time (default 1)")
    s.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    s.add_argument("--framing", choices=["tcp", "gpib"], default="tcp",
                   help="the table simulator's reply framing (default tcp)")
    s.add_argument("--scenario", help="a drive instead of the lab: built-in scenario (short, "
                   "thesis-route) or a scenario YAML file; the car's IMU and GPS receiver, no table")

    i = sub.add_parser("info", help="summarise a session file")
    i.add_argument("session", help="session file (.h5)")

    w = sub.add_parser("watch", help="a live, read-only view of a session in the browser, from "
                       "the session file (127.0.0.1 only)")
    w.add_argument("session", nargs="?", help="session file (.h5): recording now, finished, or "
                   "left unclosed by a crash")
    w.add_argument("--latest", action="store_true", help="the newest session in the folder (--out)")
    w.add_argument("--next", action="store_true", help="wait for the next session that appears "
                   "in the folder (--out), then follow it")
    w.add_argument("--out", default="sessions", help="the sessions folder for --latest and --next")
    w.add_argument("--port", type=int, default=WATCH_PORT, help=f"port on 127.0.0.1 (default "
                   f"{WATCH_PORT}; 0: any free port)")
    w.add_argument("--interval", type=_positive, default=1.0, metavar="S",
                   help="seconds between looks at the file (default 1)")
    w.add_argument("--writer-pid", type=int, metavar="PID", help="with --next: only a session "
                   "this process writes (labkit run --watch passes its own)")
    w.add_argument("--linger", type=_positive, metavar="S", help="once the session has ended (or "
                   "the --writer-pid process is gone), serve S seconds more, then stop (default: "
                   "until Ctrl-C)")
    w.add_argument("--fd", type=int, metavar="N", help="serve on this listening socket, already "
                   "bound (labkit run --watch hands over its own)")

    im = sub.add_parser("import", help="build a session from a raw IMU byte capture")
    im.add_argument("raw", help="raw IMU400CD byte capture; settings may also come from a "
                    "sidecar beside it, <capture>.yaml (keys as the options below)")
    im.add_argument("--mode", choices=["continuous", "polled"],
                    help="how the unit was read: its continuous stream, or polled one sample "
                    "at a time. Required (here or `mode:` in the sidecar): nothing in the bytes "
                    "tells, and it sets the noise the calibration assumes. The unit streams "
                    "continuously at its native rate only (the station's, else 133 Hz): a "
                    "continuous capture at another rate is refused")
    im.add_argument("--rate-hz", type=float,
                    help="the rate the capture was taken at (Hz); required here or in the sidecar")
    im.add_argument("--station", help="station file: the site, the unit's scaling by serial "
                    "number and its serial (default: LABSIM with default scaling)")
    im.add_argument("--serial", type=int,
                    help="the unit's serial number (default: the station's expected_serial)")
    im.add_argument("--table-position", type=_floats3, metavar="OUTER,MIDDLE,INNER",
                    help="table angles in degrees (default 0,0,0)")
    im.add_argument("--table-rate", type=_floats3, metavar="OUTER,MIDDLE,INNER",
                    help="table rates in deg/s (default 0,0,0)")
    im.add_argument("--label", help="label of the record segment (default: imported)")
    im.add_argument("--mounting", help="mounting id recorded in the session (default: import)")
    im.add_argument("--out", default="sessions", help="folder for the session file")
    im.add_argument("--no-table", action="store_true",
                    help="a field capture (IMU in a vehicle): no table, no segment")
    im.add_argument("--start-utc", metavar="TIME",
                    help="start of the capture, ISO 8601 (UTC unless it carries an offset, "
                    "e.g. 2006-11-20T11:31:02-03:00; default: the file's modification time)")

    ig = sub.add_parser("import-gps", help="add a GPS receiver download to a closed session")
    ig.add_argument("file", help="$PASHR,POS / NMEA sentence log, or CSV of GPS week seconds")
    ig.add_argument("--into", required=True, metavar="SESSION", help="the session file")
    ig.add_argument("--format", choices=["auto", "log", "csv"], default="auto",
                    help="log: sentences as the receiver sent them; csv: GPS week seconds; "
                    "auto (default): decided from the file's content")
    ig.add_argument("--tz", help="zone of the logging PC's clock: IANA name "
                    "(America/Sao_Paulo) or offset (-03:00); needed for local host stamps")
    ig.add_argument("--date", help="UTC date (YYYY-MM-DD) of the first fix when the file has "
                    "none (default: the session's start)")
    ig.add_argument("--vertical-velocity-unit", choices=["dm/s", "m/s"], default="dm/s",
                    help="unit of $PASHR,POS field 12 (differs between Ashtech manuals)")
    ig.add_argument("--baud", type=float, metavar="BPS",
                    help="serial rate of the logged line, to take each line's transmission "
                    "time off the host stamps")

    k = sub.add_parser("calibrate", help="estimate biases and drifts of sessions", parents=[reg])
    k.add_argument("sessions", nargs="+", help="session files or folders of them (a glob such as "
                   "sessions/* is fine: other files are skipped with a warning)")
    k.add_argument("--json", action="store_true", help="one JSON document per session")
    k.add_argument("--compare-integration", action="store_true",
                   help="free integration versus filter (thesis table 4.5 cases)")
    k.add_argument("--recompute", action="store_true",
                   help="run the filter even if the file holds a result of the same configuration")
    k.add_argument("--store", action="store_true",
                   help="record the results in the registry and append each to its session file "
                   "(never overwriting one)")
    fleet.add_arguments(k)
    k.add_argument("--tilt-sigma", type=_nonneg, metavar="DEG",
                   help="1-sigma of the IMU case's tilt on the table (deg), replacing the "
                   "procedure's and the station's mounting.tilt_sigma_deg")
    k.add_argument("--heading-sigma", type=_nonneg, metavar="DEG",
                   help="1-sigma of its heading on the table (deg), likewise")
    k.add_argument("--warm-start", metavar="SESSION|RESULT.json",
                   help="start the filter from a previous estimate: a session file (its stored "
                   "result) or a result JSON (labkit calibrate --json); the thesis reran each "
                   "stage from the one before. Stored apart from the zero-start result")
    k.add_argument("--warm-start-scale", type=_positive, default=1.0, metavar="K",
                   help="prior 1-sigma = K x the previous result's sigma (default 1)")
    k.add_argument("--model", choices=["auto", "bias", "full"], default="auto",
                   help="the full error model (scale factors, misalignments, mounting, "
                   "non-linearity, g-sensitivity; docs/calibration.md): auto (default) fits it "
                   "when the records hold at least two table states (orientation, outer rate) "
                   "and their design is well conditioned (condition number < 1e4); full fits it "
                   "whenever there are two states; bias: the biases alone, as for one "
                   "orientation. A single-orientation session gives the biases alone either way")
    k.add_argument("--export-model", metavar="FILE.yaml",
                   help="one session: write its full model as a model file a station's "
                   "imu.units entry can name (`model: FILE.yaml`)")
    k.add_argument("--noise-model", choices=["measured", "station", "datasheet"],
                   help="the white noise the sigmas assume: measured from the records (the "
                   "full model's default), the station's figures for the unit (imu.units.<serial>"
                   ".noise; the 15-state filter's default) or the data sheet's bounds (and no "
                   "bias instability); printed beside the result and kept in the JSON")
    k.add_argument("--arw", type=_positive, metavar="DEG_PER_RTHR", dest="arw_deg_rthr",
                   help="angle random walk the sigmas assume (deg/sqrt(h)), replacing the "
                   "noise model's")
    k.add_argument("--vrw", type=_positive, metavar="MPS_PER_RTHR", dest="vrw_mps_rthr",
                   help="velocity random walk (m/s/sqrt(h)), likewise")
    k.add_argument("--gyro-bias-instability", type=_nonneg, metavar="DPS",
                   dest="gyro_bias_instability_dps",
                   help="gyro bias instability (Gauss-Markov 1-sigma, deg/s) the full model "
                   "carries between its records, replacing the station's")
    k.add_argument("--accel-bias-instability", type=_nonneg, metavar="MPS2",
                   dest="accel_bias_instability_mps2",
                   help="accelerometer bias instability (m/s^2), likewise")
    k.add_argument("--bias-correlation-time", type=_positive, metavar="S",
                   dest="bias_correlation_time_s",
                   help="the bias instability's correlation time (s), likewise")

    rp = sub.add_parser("report", help="report across sessions and mountings", parents=[reg])
    rp.add_argument("sessions", nargs="*", help="session files or folders of them (a glob such as "
                    "sessions/* is fine: other files are skipped with a warning), or --serial")
    rp.add_argument("-o", "--out", required=True, help="folder to write the report into")
    rp.add_argument("--serial", type=_serial, help="take the sessions of this unit's current "
                    "results from the registry")
    rp.add_argument("--since", type=_date, help="with --serial: calibrations from this date on")
    rp.add_argument("--store", action="store_true",
                    help="record the report and its calibrations in the registry")
    fleet.add_arguments(rp)
    rp.add_argument("--include-incomplete", action="store_true",
                    help="pool runs that did not complete, or recorded less than the procedure "
                    "asked, into the repeatability analysis (default: listed apart)")
    rp.add_argument("--min-record-fraction", type=_fraction, default=None, metavar="F",
                    help="fraction of the procedure's record time a run must hold to count as "
                    "complete (default 0.9)")
    rp.add_argument("--tilt-sigma", type=_nonneg, metavar="DEG",
                    help="mounting tilt 1-sigma (deg) for every session, replacing theirs")
    rp.add_argument("--heading-sigma", type=_nonneg, metavar="DEG",
                    help="mounting heading 1-sigma (deg) for every session, likewise")
    rp.add_argument("--recalibrate", action="store_true",
                    help="calibrate every session afresh (warm starts too) instead of using "
                    "the results stored in it; nothing is written to the sessions")

    h = sub.add_parser("history", help="one unit's calibrations over time, from the registry",
                       parents=[reg])
    h.add_argument("serial", type=_serial, help="the unit's serial number")
    h.add_argument("-o", "--out", help="write index.html, history.csv/json and plots here")
    h.add_argument("--limit", type=_limit, action="append", default=[], metavar="NAME=LIMIT",
                   help="absolute pass limit on |value| of an estimate (accel_bias_x) or a "
                   "quantity (accel_bias), repeatable; default: the repeatability limits")
    h.add_argument("--store", action="store_true", help="record the history report built")

    g = sub.add_parser("registry", help="calibration registry tools")
    g_sub = g.add_subparsers(dest="registry_command", required=True, metavar="SUBCOMMAND")
    g_sub.add_parser("init", parents=[reg], help="create the registry (or check it is current)")
    g_sub.add_parser("upgrade", parents=[reg], help="bring the registry's schema up to date")
    gl = g_sub.add_parser("list", parents=[reg], help="list current calibrations")
    gl.add_argument("--serial", type=_serial, help="only this unit's calibrations")
    gl.add_argument("--since", type=_date, help="only calibrations from this date on "
                    "(2026-03-01, or an ISO time)")
    gl.add_argument("--history", action="store_true", help="superseded results too")
    gl.add_argument("--json", action="store_true", help="a JSON list instead of a table")
    gs = g_sub.add_parser("show", parents=[reg], help="one calibration in full")
    gs.add_argument("id", type=int, help="the calibration's id (as `labkit registry list` shows)")
    gs.add_argument("--json", action="store_true", help="a JSON document instead of text")
    gx = g_sub.add_parser("supersede", parents=[reg], help="replace one result by another")
    gx.add_argument("id", type=int, help="the calibration that is replaced")
    gx.add_argument("--by", type=int, required=True, metavar="ID",
                    help="the calibration that replaces it")
    gx.add_argument("--reason", required=True, help="why, in words (kept in the registry)")
    gx.add_argument("--operator", help="who decided it (default: login name)")

    st = sub.add_parser("station", help="station file tools")
    st_sub = st.add_subparsers(dest="station_command", required=True, metavar="SUBCOMMAND")
    stc = st_sub.add_parser("check", help="validate a station file and identify its instruments",
                            epilog="exit status: 0 every instrument identified; 1 one was not, or "
                            "is not the station's; 2 a bad file; 3 the table is live (an axis "
                            "closed or turning) and no labkit process owns it: `labkit stop` "
                            "brings it to the safe state")
    stc.add_argument("file", nargs="?", help="station file (default: the built-in one)")

    sp = sub.add_parser("stop", help="bring the table to its safe state (every axis off, "
                        "interlocks open) and read it back",
                        epilog="exit status: 0 the table is safe (read back); 2 it could not be "
                        "reached, or a bad option; 3 the stop was not confirmed. A table in use by "
                        "a labkit run is stopped too (the run then ends, saying why).")
    sp.add_argument("--station", help="station file whose table to stop (default: the built-in "
                    "one, whose simulated table has nothing to stop)")
    sp.add_argument("--table", help="a VISA resource (overrides the station's table)")

    sc = sub.add_parser("schema", help="write the procedure JSON Schema (for editors)")
    sc.add_argument("-o", "--out", help="file to write (default: standard output)")

    nv = sub.add_parser("navigate", help="loosely coupled IMU/GPS navigation of a drive")
    nv.add_argument("session", nargs="?", help="a recorded field session (.h5: its imu and gps "
                    "groups; errors against the truth when it is a simulated drive)")
    nv.add_argument("--scenario",
                    help="instead of a session: a built-in scenario (short, thesis-route) or a "
                    "scenario YAML file, simulated in-process")
    nv.add_argument("--seed", type=int, help="simulation seed (default: the scenario's)")
    nv.add_argument("-o", "--out", help="folder for the report (default: none written)")
    nv.add_argument("--pdop-max", type=_float,
                    help="gate fixes' position above this PDOP (default 5; inf: use every fix)")
    nv.add_argument("--gate-velocity", action="store_true", help="gate the velocity too")
    nv.add_argument("--initial-attitude", type=_floats3, metavar="ROLL,PITCH,YAW",
                    help="degrees (default: levelling and the GPS course)")
    nv.add_argument("--calibration", help="calibration JSON (labkit calibrate --json)")
    nv.add_argument("--nav-config", metavar="FILE", help="navigation config (YAML): any of "
                    "the navigator's models by name (docs/navigation.md); flags win over it")
    g = nv.add_argument_group("models (defaults: docs/navigation.md, 'Models and their "
                              "defaults')")
    for flag, name, what in _NAV_FLAGS:
        g.add_argument(flag, dest=name, type=_float, metavar="X", help=what)
    g.add_argument("--static-period", type=_floats2, metavar="T0,T1", help="seconds on the "
                   "session clock (default: found from the IMU, the GPS speed a check)")
    g.add_argument("--no-nonholonomic", dest="nonholonomic", action="store_const", const=False,
                   help="no lateral-velocity constraint (the vehicle may slide sideways)")
    g.add_argument("--fixed-gps-noise", dest="estimate_gps_noise", action="store_const",
                   const=False, help="the configured GPS noise as it is (no scale estimated "
                   "from the innovations)")
    g.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="any navigation option by name (repeatable)")
    nv.add_argument("--json", action="store_true", help="print summary.json")

    rep = sub.add_parser("repair", help="make a crashed session file readable by every tool")
    rep.add_argument("session", help="session file (.h5)")
    return p


def _ignore(signum, frame) -> None:
    pass


def cmd_run(a) -> int:
    global _HARD_EXIT
    from labkit.procedure.runner import RunOptions, parse_sim_faults, run
    from labkit.ui import RunUI, print_end

    faults = parse_sim_faults(a.sim_fault)
    ui = RunUI(quiet=a.quiet)
    if a.watch:
        from labkit.watch.launch import start_beside
        w = start_beside(a.out)
        print(f"watch: {w.url} (live, read-only view of this run; watcher pid {w.pid})",
              file=sys.stderr, flush=True)
    # The run installs its own handlers and restores these: a Ctrl-C that lands after the run
    # has ended must not cut the end of the output (the status, the table, the session path).
    # (A Python handler, not SIG_IGN: children started by the run must not inherit deafness.)
    late = {sig: signal.signal(sig, _ignore) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            res = run(RunOptions(procedure=a.procedure, station=a.station, imu=a.imu,
                                 table=a.table, mounting=a.mounting, operator=a.operator,
                                 out_dir=a.out, speed=a.speed, seed=a.seed,
                                 calibrate=not a.no_calibrate, sim_imu_faults=faults.imu,
                                 sim_table_faults=faults.table, gps=a.gps,
                                 scenario=a.scenario, sim_gps_faults=faults.gps,
                                 sim_disk_faults=faults.disk), ui)
        finally:
            ui.close()
        table = res.calibration.summary_table() if res.calibration is not None else None
        if table is not None and getattr(res, "full_model", None):
            from labkit.calib.full_run import summary_table
            table += "\n" + summary_table(res.full_model)
        print_end(res, table)
    finally:
        for sig, old in late.items():
            signal.signal(sig, old)
    # Everything is written and closed (session, simulators, guardian, locks) and the end is
    # printed: the interpreter's teardown (numba's compiler among it, ~0.25 s) has nothing
    # left to do that anyone waits for.
    _HARD_EXIT = True
    return res.exit_code


def cmd_check(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.plan import compile_plan, format_plan
    from labkit.procedure.resolve import resolve_procedure

    station = load_station(a.station)
    proc = resolve_procedure(a.procedure, station.procedures_dir)
    scenario = None
    if a.scenario is not None:
        from labkit.sim.scenario import load_scenario
        scenario = load_scenario(a.scenario)
    plan = compile_plan(str(proc.path), station, scenario)
    print(format_plan(plan))
    note = _design_note(plan, station)
    if note:
        print(f"# {note}")
    return 0


def _design_note(plan, station) -> str | None:
    """The full-model design of a plan's records, as a comment about the plan."""
    from labkit.calib.full_run import design_note, design_of
    from labkit.procedure.orient import plan_orientations

    if getattr(plan, "field", False):
        return None
    try:
        angles, rates, durations = plan_orientations(plan)
    except LabkitError:              # a record turning the middle or inner axis: no model
        return None
    if len(angles) == 0:
        return None
    return design_note(design_of(angles, rates, durations, station.site, station.mounting))


def cmd_procedures(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.resolve import list_procedures

    station = load_station(a.station)
    lab = station.procedures_dir
    if lab and not os.path.isdir(os.path.expanduser(lab)):
        _warn("procedures", f"the station's procedures_dir {lab} is not a folder")
    entries = list_procedures(lab)
    width = max((len(e.name) for e in entries), default=0)
    for e in entries:
        print(f"{e.name:<{width}}  {e.summary}")
        print(f"{'':<{width}}  {e.path} ({e.source})")
    if not entries:
        print("no procedures found")
    return 0


def cmd_sim(a) -> int:
    from labkit.sim.serve import SimConfig, start_in_process

    if a.scenario is not None:
        from labkit.sim.scenario import load_scenario
        load_scenario(a.scenario)            # a bad file is one clear line, before anything starts
        cfg = SimConfig(speed=a.speed, seed=a.seed, scenario=a.scenario)
    else:
        gps = {"messages": ["POS"], "period_s": 0.5, "seed": a.seed}
        cfg = SimConfig(speed=a.speed, seed=a.seed, framing=a.framing, gps=gps)
    with start_in_process(cfg) as h:
        print(f"IMU simulator (IMU400CD): {h.imu_port}")
        if h.table_resource is not None:
            print(f"table simulator (ACL3000, {a.framing} framing): {h.table_resource}")
        period = h.gps_sim.state.period_s
        print(f"GPS simulator (Ashtech Z-12, $PASHR,POS every {period:g} s): {h.gps_port}")
        if a.scenario is not None:
            d = h.truth["drive"]
            print(f"drive {d['scenario']}: {d['duration_s']:.0f} s from {d['start_utc']}, parked "
                  f"the first {d['parked_at_start_s']:.0f} s; no table")
        print(f"clock x{a.speed:g}, seed {a.seed}. Try:")
        print(f"  python -m serial.tools.miniterm {h.imu_port} 38400")
        print(f"  python -m serial.tools.miniterm {h.gps_port} 9600")
        if h.table_resource is not None:
            print(f"  pyvisa-shell -b py   then: open {h.table_resource}")
        print("Ctrl-C to stop.", flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            print("simulators stopped")
    return 0


def cmd_info(a) -> int:
    from labkit.session.summary import summarize

    print(summarize(a.session))
    return 0


def cmd_watch(a) -> int:
    from labkit.watch.launch import watch

    return watch(a.session, latest=a.latest, next_session=a.next, out=a.out, port=a.port,
                 interval_s=a.interval, writer_pid=a.writer_pid, linger_s=a.linger, fd=a.fd,
                 announce=lambda line: print(line, flush=True))


def cmd_import(a) -> int:
    from labkit.core.gpstime import parse_utc
    from labkit.core.station import load_station
    from labkit.session.importer import capture_settings, import_raw

    given = {"mode": a.mode, "rate_hz": a.rate_hz, "serial": a.serial, "station": a.station,
             "table_position_deg": a.table_position, "table_rate_dps": a.table_rate,
             "label": a.label, "mounting": a.mounting, "start_utc": a.start_utc}
    got, sources = capture_settings(a.raw, given)
    if got.get("rate_hz") is None:
        raise LabkitError(f"{a.raw}: --rate-hz is required (or `rate_hz:` in the sidecar)")
    station = load_station(got["station"]) if got.get("station") else None
    if station is not None:
        from labkit.calib.unit_model import check_station_units
        check_station_units(station)
    start = parse_utc(got["start_utc"]) if got.get("start_utc") else None
    path = import_raw(a.raw, a.out, rate_hz=got["rate_hz"], mode=got["mode"],
                      table_position_deg=got.get("table_position_deg", (0.0, 0.0, 0.0)),
                      table_rate_dps=got.get("table_rate_dps", (0.0, 0.0, 0.0)),
                      label=got.get("label", "imported"), imu_serial=got.get("serial"),
                      mounting_id=got.get("mounting", "import"), start_utc=start,
                      table=not a.no_table, station=station, sources=sources)
    if station is not None:
        _compensate_import(path, station)
    print(path)
    return 0


def _compensate_import(path, station) -> None:
    """Compensated samples beside the raw ones when the station names the unit's model."""
    from labkit.calib.unit_model import compensate_session, unit_model
    from labkit.session.store import SessionStore

    ref = unit_model(station, SessionStore.open(path, lazy_imu=True, results=False).imu_serial)
    if ref is not None:
        prov = compensate_session(path, ref)
        print(f"compensated samples recorded (imu_compensated/) with the model "
              f"{prov['model_file']} (sha256 {prov['model_sha256'][:12]})", file=sys.stderr)


def cmd_import_gps(a) -> int:
    from datetime import date

    from labkit.session.gps_import import import_gps

    day = None
    if a.date is not None:
        try:
            day = date.fromisoformat(a.date)
        except ValueError:
            raise LabkitError(f"--date {a.date!r}: expected YYYY-MM-DD") from None
    res = import_gps(a.file, a.into, fmt=a.format, tz=a.tz, day=day,
                     vertical_velocity_unit=a.vertical_velocity_unit, line_rate_bps=a.baud)
    print(res.summary())
    return 0


def _registry_url(a) -> str:
    from labkit import registry

    url = registry.resolve_url(a.registry, a.station)
    registry.engine(url)            # open (and migrate) now: a bad URL fails before any work
    return url


def _print_failure(command: str, o) -> None:
    print(f"labkit {command}: error: {o.error}", file=sys.stderr)
    if o.detail:
        print(o.detail.rstrip(), file=sys.stderr)


def _failure_status(outcomes) -> int:
    """0 all done; 1 an unexpected failure; 2 a session labkit could not read (or a mistake);
    4 (EXIT_CALIBRATION_FAILED) sessions read whose calibration failed or was not stored."""
    from labkit.core.status import EXIT_CALIBRATION_FAILED

    bad = [o for o in outcomes if not o.ok]
    if not bad:
        return 0
    if any(o.unexpected for o in bad):
        return 1
    return (EXIT_CALIBRATION_FAILED
            if all(o.exit_code == EXIT_CALIBRATION_FAILED for o in bad) else 2)


def _warn(command: str, message: str) -> None:
    print(f"labkit {command}: warning: {message}", file=sys.stderr)


def session_inputs(command: str, paths) -> list[str]:
    """The session files among `paths` (a shell glob such as sessions/*): a folder stands for
    the .h5 files in it, anything else that is not a session file is skipped with a warning.
    None at all is an error. One file named alone is passed on as it is: what is wrong with it
    is then said by the tool that opens it, in one line."""
    from pathlib import Path

    from labkit.session.store import is_session_file

    if len(paths) == 1 and not Path(paths[0]).is_dir():
        return [str(paths[0])]
    out: list[str] = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            found = sorted(str(f) for f in path.glob("*.h5") if is_session_file(f))
            if not found:
                _warn(command, f"{p}: folder holds no session files; skipped")
            out += found
        elif not path.exists():
            _warn(command, f"{p}: no such file; skipped")
        elif not is_session_file(path):
            _warn(command, f"{p}: not a session file; skipped")
        else:
            out.append(str(p))
    if not out:
        raise LabkitError("no session files among the inputs: " + " ".join(map(str, paths)))
    return out


def _noise_figures(a) -> tuple:
    from labkit.calib.noise import FIGURES

    return tuple((k, getattr(a, k)) for k in FIGURES if getattr(a, k, None) is not None)


def cmd_calibrate(a) -> int:
    from labkit.calib.run import compare_integration_session
    from labkit.core import fleet
    from labkit.registry.jobs import CalibrateJob, calibrate_job

    if a.compare_integration:
        if a.store or a.workers or a.scheduler:
            raise LabkitError("--compare-integration runs here and registers nothing: drop "
                              "--store, --workers and --scheduler")
        for path in session_inputs("calibrate", a.sessions):
            rows = compare_integration_session(path)
            if a.json:
                print(json.dumps({"session": path, "cases": rows}))
            else:
                from labkit.calib.run import format_comparison
                print(format_comparison(path, rows))
        return 0
    options = fleet.options_from_args(a)
    if a.export_model is not None and len(a.sessions) != 1:
        raise LabkitError("--export-model writes one model file: give one session")
    if a.export_model is not None and a.model == "bias":
        raise LabkitError("--export-model needs the full model: drop --model bias")
    export = os.path.abspath(a.export_model) if a.export_model else None
    # a warm-started result is kept in the session beside the zero-start one and never
    # registered: the calibration of a session is the one from zero
    url = _registry_url(a) if a.store and not a.warm_start else None
    warm = (os.path.abspath(a.warm_start) if a.warm_start and options.distributed
            else a.warm_start)
    jobs = [CalibrateJob(p, where=os.path.abspath(p) if options.distributed else None,
                         store_in_file=a.store, reuse=not a.recompute, facts=url is not None,
                         tilt_sigma_deg=a.tilt_sigma, heading_sigma_deg=a.heading_sigma,
                         warm_start=warm, warm_sigma_scale=a.warm_start_scale,
                         model=a.model, export_model=export, noise_model=a.noise_model,
                         noise_figures=_noise_figures(a))
            for p in session_inputs("calibrate", a.sessions)]

    def show(o) -> None:
        if not o.ok:
            _print_failure("calibrate", o)
            return
        result = o.value["result"]
        for w in o.value.get("warnings") or ():
            print(f"labkit calibrate: warning: {w}", file=sys.stderr)
        record = result.get("record") or {}
        if not record.get("complete", True):
            print(f"labkit calibrate: warning: {o.item.path}: incomplete record: "
                  f"{record.get('reason')}", file=sys.stderr)
        if a.json:
            print(json.dumps(result), flush=True)
        else:
            from labkit.calib.result import CalibResult
            print(o.item.path)
            print(CalibResult.from_json_dict(result).summary_table(), flush=True)
            if result.get("full_model") is not None:
                from labkit.calib.full_run import summary_table
                print(summary_table(result["full_model"]), flush=True)
        if o.value.get("exported"):
            print(f"{o.item.path}: full model written to {o.value['exported']}",
                  file=sys.stderr if a.json else sys.stdout)
        if url is not None:
            from labkit import registry
            rec = registry.record_calibration(url, registry.SessionFacts.from_dict(o.value["facts"]),
                                              result)
            note = (f"registered as calibration {rec.id}" if rec.new
                    else f"already registered as calibration {rec.id}")
            if rec.superseded:
                note += " (supersedes " + ", ".join(map(str, rec.superseded)) + ")"
            print(f"{o.item.path}: {note}", file=sys.stderr if a.json else sys.stdout)

    outcomes = fleet.run(calibrate_job, jobs, options, on_outcome=show, name="calibrate")
    global _HARD_EXIT
    _HARD_EXIT = _HARD_EXIT or any(o.hdf5_write_failed for o in outcomes)
    failed = sum(1 for o in outcomes if not o.ok)
    if failed and len(jobs) > 1:          # one session's own error line says it all
        print(f"labkit calibrate: {failed} of {len(jobs)} sessions failed", file=sys.stderr)
    return _failure_status(outcomes)


def cmd_report(a) -> int:
    from labkit.core import fleet
    from labkit.report.build import ReportOptions, build_report

    if a.since and a.serial is None:
        raise LabkitError("--since needs --serial")
    if a.serial is not None and a.sessions:
        raise LabkitError("give session files or --serial, not both")
    if a.serial is None and not a.sessions:
        raise LabkitError("give session files (or folders), or --serial N to take them from "
                          "the registry")
    url = _registry_url(a) if (a.store or a.serial is not None) else None
    paths = session_inputs("report", a.sessions) if a.sessions else []
    if a.serial is not None:
        from labkit import registry
        paths = registry.session_paths(url, a.serial, since=a.since)
    kw = {"include_incomplete": a.include_incomplete, "tilt_sigma_deg": a.tilt_sigma,
          "heading_sigma_deg": a.heading_sigma, "reuse_stored": not a.recalibrate}
    if a.min_record_fraction is not None:
        kw["min_record_fraction"] = a.min_record_fraction
    index = build_report(paths, a.out,
                         options=ReportOptions(fleet=fleet.options_from_args(a), **kw))
    print(index)
    with open(os.path.join(a.out, "summary.json"), encoding="utf-8") as f:
        sessions = json.load(f)["sessions"]
    failed = [s for s in sessions if s.get("calibration_error")]
    for s in failed:
        err = s["calibration_error"]
        print(f"labkit report: error: {err if s['path'] in err else s['path'] + ': ' + err}",
              file=sys.stderr)
    if a.store:
        from labkit import registry
        rid, n = registry.record_report_folder(url, a.out, index, sessions)
        print(f"registered as report {rid} ({n} calibration(s) of its sessions registered)")
    return 2 if failed else 0


def cmd_history(a) -> int:
    from labkit import registry
    from labkit.registry.history import HistoryOptions, build_history, format_history, history_doc

    url = _registry_url(a)
    opts = HistoryOptions(absolute_limits=dict(a.limit))
    if a.out:
        doc = build_history(url, a.serial, a.out, opts)
    else:
        if a.store:
            raise LabkitError("--store records a history report: give -o DIR")
        doc = history_doc(registry.calibrations(url, a.serial), a.serial, opts)
    print(format_history(doc))
    if a.out:
        print(doc["index"])
        if a.store:
            rid = registry.record_report(url, a.out, doc["index"], [
                {"session_path": c["session_path"], "session_sha256": c["session_sha256"],
                 "calibration_id": c["id"]} for c in doc["calibrations"]], kind="history")
            print(f"registered as report {rid}")
    return 0


def cmd_registry(a) -> int:
    from labkit import registry
    from labkit.registry.text import format_entry, format_list

    url = registry.resolve_url(a.registry, a.station)
    c = a.registry_command
    if c in ("init", "upgrade"):
        before, head = registry.migrate(url)
        state = ("created" if before is None else
                 f"upgraded from {before}" if before != head else "already current")
        print(f"registry {registry.shown(url)}: schema {head} ({state})")
        return 0
    if c == "list":
        entries = registry.calibrations(url, a.serial, history=a.history, since=a.since)
        print(json.dumps([e.to_dict() for e in entries], indent=1) if a.json
              else format_list(entries, a.history))
        return 0
    if c == "show":
        e = registry.calibration(url, a.id)
        print(json.dumps(e.to_dict(), indent=1) if a.json else format_entry(e))
        return 0
    import getpass
    registry.supersede(url, a.id, a.by, a.reason, a.operator or getpass.getuser())
    print(f"calibration {a.id} superseded by {a.by}: {a.reason}")
    return 0


def cmd_station(a) -> int:
    from labkit.core.station import load_station, station_report
    from labkit.core.status import EXIT_TABLE_UNSAFE
    from labkit.procedure.identify import identify_station, look_first

    station = load_station(a.file)
    live = look_first(station)                  # a live table is said before anything else
    if live.first:
        print(live.first)
    print(station_report(station))
    lines = identify_station(station, skip_table=live.owned) + live.lines
    for line in lines:
        print(line)
    if live.first:
        return EXIT_TABLE_UNSAFE
    return 1 if any("not identified" in ln or "MISMATCH" in ln for ln in lines) else 0


def cmd_stop(a) -> int:
    from labkit.core.errors import TableError
    from labkit.core.station import SIM, load_station
    from labkit.core.status import EXIT_OK, EXIT_TABLE_UNSAFE
    from labkit.instruments.locks import describe_holder
    from labkit.procedure.table_look import look_at_station_table

    station = load_station(a.station)
    resource = a.table or station.table.resource
    if resource == SIM:
        raise LabkitError("the station's table is the built-in simulator, which lives only inside "
                          "a run: give --table RESOURCE (a `labkit sim` table) or a station with "
                          "a real one")
    def progress(report, attempts, elapsed_s):
        print(f"not confirmed yet after {elapsed_s:.1f} s ({attempts} attempts): "
              f"{report.summary()}; trying again (Ctrl-C gives up)", flush=True)

    try:
        found = look_at_station_table(station.model_copy(update={"table": station.table.model_copy(
            update={"resource": resource})}), resource, "stop", stop=True, force=True,
            patience_s=None, on_attempt=progress)
    except TableError as e:
        raise LabkitError(f"cannot reach the table: {e}") from None
    except KeyboardInterrupt:
        print("TABLE NOT CONFIRMED SAFE: the stop was given up by hand; check the table before "
              "anyone approaches it; exit status 3")
        return EXIT_TABLE_UNSAFE
    look = found.look
    if found.owner is not None:
        print(f"note: the table was in use by {describe_holder(found.owner)}; it was stopped "
              "anyway (that run ends, saying why)")
    print(f"before: {look.summary()}")
    stop = look.stop
    if stop is not None and stop.confirmed:
        print(f"table safe: {stop.summary()} (read back, attempt {stop.attempts})")
        return EXIT_OK
    print(f"TABLE NOT CONFIRMED SAFE: {stop.summary() if stop is not None else 'no read-back'}; "
          "check the table before anyone approaches it; exit status 3")
    return EXIT_TABLE_UNSAFE


def cmd_schema(a) -> int:
    from labkit.procedure.schema import json_schema

    text = json.dumps(json_schema(), indent=2)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            f.write(text + "\n")
        print(a.out)
    else:
        print(text)
    return 0


def cmd_repair(a) -> int:
    from labkit.session.repair import repair_session

    print(repair_session(a.session))
    return 0


def cmd_navigate(a) -> int:
    from labkit.nav.config import load_nav_config, nav_options, parse_setting
    from labkit.report.navigation import navigate_scenario, navigate_session

    if (a.session is None) == (a.scenario is None):
        raise LabkitError("give a session file or --scenario NAME (one of them)")
    settings = load_nav_config(a.nav_config) if a.nav_config else {}
    settings.update(dict(parse_setting(x) for x in a.set))
    flags = {name: getattr(a, name) for _, name, _ in _NAV_FLAGS}
    flags.update(static_period_s=a.static_period, nonholonomic=a.nonholonomic,
                 estimate_gps_noise=a.estimate_gps_noise, pdop_max=a.pdop_max,
                 gate_velocity=a.gate_velocity or None, initial_attitude_deg=a.initial_attitude)
    options = nav_options(settings, **flags)
    common = dict(out_dir=a.out, options=options, calibration=a.calibration)
    if a.session is not None:
        if a.seed is not None:
            raise LabkitError("--seed is for --scenario: a session holds its own data")
        doc, index = navigate_session(a.session, **common)
    else:
        doc, index = navigate_scenario(a.scenario, seed=a.seed, **common)
    if a.json:
        print(json.dumps(doc))
    else:
        from labkit.report.navigation import format_summary
        print(format_summary(doc))
        if index is not None:
            print(index)
    return 0


COMMANDS = {"run": cmd_run, "check": cmd_check, "procedures": cmd_procedures, "sim": cmd_sim,
            "info": cmd_info, "watch": cmd_watch,
            "import": cmd_import, "calibrate": cmd_calibrate, "report": cmd_report,
            "station": cmd_station, "stop": cmd_stop, "schema": cmd_schema, "repair": cmd_repair,
            "navigate": cmd_navigate, "import-gps": cmd_import_gps,
            "history": cmd_history, "registry": cmd_registry}


# Leave without the interpreter's teardown: after a run has ended (nothing is left open), and
# after HDF5 failed mid-write (its teardown at exit can then crash).
_HARD_EXIT = False


def _plain_warning(message, category, filename, lineno, line=None) -> str:
    # A library's warning reaches the technician as a sentence, not as `module.py:109: ...`.
    return f"labkit: warning: {message}\n"


def main(argv=None) -> int:
    global _HARD_EXIT
    warnings.formatwarning = _plain_warning
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except LabkitError as e:
        print(f"labkit {args.command}: error: {e}", file=sys.stderr)
        _HARD_EXIT = _HARD_EXIT or getattr(e, "hdf5_write_failed", False)
        return getattr(e, "exit_code", 2)   # 3: refused, and a table found live stays unsafe
    except KeyboardInterrupt:
        print(f"labkit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def entry() -> None:
    """The `labkit` command. After a run, and after a failed HDF5 write (a full disk: the
    library's state can then crash the interpreter's teardown), the table is safe, the session
    closed as far as it can be and the end printed, so the process leaves without that
    teardown."""
    rc = main()
    if _HARD_EXIT:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass                          # a closed pipe: nothing more can be said
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
