"""labkit command line. User mistakes print one clear line and exit 2; never a traceback."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from labkit import __version__
from labkit.core.errors import LabkitError


def _floats3(text: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return vals


def _speed(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="labkit", description=(
        "IMU calibration on a three-axis rate table: run procedures, record sessions, "
        "calibrate, report."))
    p.add_argument("--version", action="version", version=f"labkit {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a procedure and record a session")
    r.add_argument("procedure", help="a procedure file, or the name of one in the lab's "
                   "procedure folder or shipped with labkit (`labkit procedures` lists them)")
    r.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    r.add_argument("--imu", help="'sim' or a serial port / pyserial URL (overrides the station)")
    r.add_argument("--table", help="'sim' or a VISA resource (overrides the station)")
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
                   "velocity_trip_at_s, axis (table). Times are simulator-clock seconds from "
                   "its start; see docs/reliability.md")

    c = sub.add_parser("check", help="validate a procedure and print its plan: every command the "
                       "run will send")
    c.add_argument("procedure", help="a procedure file or name (as for run)")
    c.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")

    pr = sub.add_parser("procedures", help="list the procedures labkit finds by name")
    pr.add_argument("--station", help="station file whose procedures_dir is searched first")

    s = sub.add_parser("sim", help="start the simulators (IMU, table, GPS) until Ctrl-C")
    s.add_argument("--speed", type=_speed, default=1.0,
                   help="simulated clock as a multiple of real time (default 1)")
    s.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    s.add_argument("--framing", choices=["tcp", "gpib"], default="tcp",
                   help="the table simulator's reply framing (default tcp)")

    i = sub.add_parser("info", help="summarise a session file")
    i.add_argument("session", help="session file (.h5)")

    im = sub.add_parser("import", help="build a session from a raw IMU byte capture")
    im.add_argument("raw", help="raw IMU400CD byte capture")
    im.add_argument("--rate-hz", type=float, required=True,
                    help="the rate the capture was taken at (Hz)")
    im.add_argument("--mode", choices=["continuous", "polled"], default="continuous")
    im.add_argument("--table-position", type=_floats3, default=(0.0, 0.0, 0.0),
                    metavar="OUTER,MIDDLE,INNER", help="table angles in degrees")
    im.add_argument("--table-rate", type=_floats3, default=(0.0, 0.0, 0.0),
                    metavar="OUTER,MIDDLE,INNER", help="table rates in deg/s")
    im.add_argument("--label", default="imported", help="label of the record segment")
    im.add_argument("--serial", type=int, help="the unit's serial number")
    im.add_argument("--mounting", default="import", help="mounting id recorded in the session")
    im.add_argument("--out", default="sessions", help="folder for the session file")
    im.add_argument("--no-table", action="store_true",
                    help="a field capture (IMU in a vehicle): no table, no segment")
    im.add_argument("--start-utc", metavar="TIME",
                    help="start of the capture, ISO 8601 (UTC unless it carries an offset, "
                    "e.g. 2006-11-20T11:31:02-03:00; default: the file's modification time)")

    ig = sub.add_parser("import-gps", help="add a GPS receiver download to a closed session")
    ig.add_argument("file", help="$PASHR,POS / NMEA sentence log, or CSV of GPS week seconds")
    ig.add_argument("--into", required=True, metavar="SESSION", help="the session file")
    ig.add_argument("--format", choices=["auto", "log", "csv"], default="auto")
    ig.add_argument("--tz", help="zone of the logging PC's clock: IANA name "
                    "(America/Sao_Paulo) or offset (-03:00); needed for local host stamps")
    ig.add_argument("--date", help="UTC date (YYYY-MM-DD) of the first fix when the file has "
                    "none (default: the session's start)")
    ig.add_argument("--vertical-velocity-unit", choices=["dm/s", "m/s"], default="dm/s",
                    help="unit of $PASHR,POS field 12 (differs between Ashtech manuals)")
    ig.add_argument("--baud", type=float, metavar="BPS",
                    help="serial rate of the logged line, to take each line's transmission "
                    "time off the host stamps")

    k = sub.add_parser("calibrate", help="estimate biases and drifts of sessions")
    k.add_argument("sessions", nargs="+", help="session files (.h5); other files are skipped")
    k.add_argument("--json", action="store_true", help="one JSON document per session")
    k.add_argument("--compare-integration", action="store_true",
                   help="free integration versus filter (thesis table 4.5 cases)")
    k.add_argument("--store", action="store_true",
                   help="append the result to each session file (never overwriting one)")
    k.add_argument("--recompute", action="store_true",
                   help="run the filter even if the file holds a result of the same configuration")

    rp = sub.add_parser("report", help="report across sessions and mountings")
    rp.add_argument("sessions", nargs="+", help="session files or folders of them")
    rp.add_argument("-o", "--out", required=True, help="folder to write the report into")

    st = sub.add_parser("station", help="station file tools")
    st_sub = st.add_subparsers(dest="station_command", required=True, metavar="SUBCOMMAND")
    stc = st_sub.add_parser("check", help="validate a station file and identify its instruments")
    stc.add_argument("file", nargs="?", help="station file (default: the built-in one)")

    sc = sub.add_parser("schema", help="write the procedure JSON Schema (for editors)")
    sc.add_argument("-o", "--out", help="file to write (default: standard output)")

    nv = sub.add_parser("navigate", help="loosely coupled IMU/GPS navigation of a drive")
    nv.add_argument("--scenario", required=True,
                    help="built-in scenario (short, thesis-route) or a scenario YAML file; "
                    "simulated in-process")
    nv.add_argument("--seed", type=int, help="simulation seed (default: the scenario's)")
    nv.add_argument("-o", "--out", help="folder for the report (default: none written)")
    nv.add_argument("--pdop-max", type=_speed, default=5.0,
                    help="gate fixes' position above this PDOP (inf: use every fix)")
    nv.add_argument("--gate-velocity", action="store_true", help="gate the velocity too")
    nv.add_argument("--initial-attitude", type=_floats3, metavar="ROLL,PITCH,YAW",
                    help="degrees (default: levelling and the GPS course)")
    nv.add_argument("--calibration", help="calibration JSON (labkit calibrate --json)")
    nv.add_argument("--json", action="store_true", help="print summary.json")

    rep = sub.add_parser("repair", help="make a crashed session file readable by every tool")
    rep.add_argument("session", help="session file (.h5)")
    return p


def cmd_run(a) -> int:
    global _HARD_EXIT
    from labkit.procedure.runner import RunOptions, parse_sim_faults, run
    from labkit.ui import RunUI, print_end

    imu_faults, table_faults = parse_sim_faults(a.sim_fault)
    ui = RunUI(quiet=a.quiet)
    res = run(RunOptions(procedure=a.procedure, station=a.station, imu=a.imu, table=a.table,
                         mounting=a.mounting, operator=a.operator, out_dir=a.out, speed=a.speed,
                         seed=a.seed, calibrate=not a.no_calibrate, sim_imu_faults=imu_faults,
                         sim_table_faults=table_faults), ui)
    print_end(res, res.calibration.summary_table() if res.calibration is not None else None)
    _HARD_EXIT = _HARD_EXIT or getattr(res, "hdf5_write_failed", False)
    return res.exit_code


def cmd_check(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.plan import compile_plan, format_plan
    from labkit.procedure.resolve import resolve_procedure

    station = load_station(a.station)
    proc = resolve_procedure(a.procedure, station.procedures_dir)
    print(format_plan(compile_plan(str(proc.path), station)))
    return 0


def cmd_procedures(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.resolve import list_procedures

    station = load_station(a.station)
    for name, source, desc in list_procedures(station.procedures_dir):
        print(f"{name:<20} {source:<20} {desc}")
    return 0


def cmd_sim(a) -> int:
    from labkit.sim.serve import SimConfig, start_in_process

    gps = {"messages": ["POS"], "period_s": 0.5, "seed": a.seed}
    with start_in_process(SimConfig(speed=a.speed, seed=a.seed, framing=a.framing, gps=gps)) as h:
        print(f"IMU simulator (IMU400CD): {h.imu_port}")
        print(f"table simulator (ACL3000, {a.framing} framing): {h.table_resource}")
        print(f"GPS simulator (Ashtech Z-12, $PASHR,POS every 0.5 s): {h.gps_port}")
        print(f"clock x{a.speed:g}, seed {a.seed}. Try:")
        print(f"  python -m serial.tools.miniterm {h.imu_port} 38400")
        print(f"  python -m serial.tools.miniterm {h.gps_port} 9600")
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


def cmd_import(a) -> int:
    from labkit.session.importer import import_raw

    start = None
    if a.start_utc is not None:
        from labkit.core.gpstime import parse_utc
        start = parse_utc(a.start_utc)
    path = import_raw(a.raw, a.out, rate_hz=a.rate_hz, mode=a.mode,
                      table_position_deg=a.table_position, table_rate_dps=a.table_rate,
                      label=a.label, imu_serial=a.serial, mounting_id=a.mounting,
                      start_utc=start, table=not a.no_table)
    print(path)
    return 0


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


def cmd_calibrate(a) -> int:
    from labkit.calib.run import calibrate_session, compare_integration_session

    for path in a.sessions:
        if a.compare_integration:
            rows = compare_integration_session(path)
            if a.json:
                print(json.dumps({"session": path, "cases": rows}))
            else:
                from labkit.calib.run import format_comparison
                print(format_comparison(path, rows))
            continue
        res = calibrate_session(path, store=a.store, reuse=not a.recompute)
        if a.json:
            print(json.dumps(res.to_json_dict(session_path=path)))
        else:
            print(path)
            print(res.summary_table())
    return 0


def cmd_report(a) -> int:
    from labkit.report.build import build_report

    print(build_report(a.sessions, a.out))
    return 0


def cmd_station(a) -> int:
    from labkit.core.station import load_station, station_report
    from labkit.procedure.identify import identify_station

    station = load_station(a.file)
    print(station_report(station))
    lines = identify_station(station)
    for line in lines:
        print(line)
    return 1 if any("not identified" in ln or "MISMATCH" in ln for ln in lines) else 0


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
    from labkit.report.navigation import navigate_scenario

    doc, index = navigate_scenario(a.scenario, seed=a.seed, out_dir=a.out, pdop_max=a.pdop_max,
                                   gate_velocity=a.gate_velocity,
                                   initial_attitude_deg=a.initial_attitude,
                                   calibration=a.calibration)
    if a.json:
        print(json.dumps(doc))
    else:
        from labkit.report.navigation import format_summary
        print(format_summary(doc))
        if index is not None:
            print(index)
    return 0


COMMANDS = {"run": cmd_run, "check": cmd_check, "procedures": cmd_procedures, "sim": cmd_sim,
            "info": cmd_info,
            "import": cmd_import, "calibrate": cmd_calibrate, "report": cmd_report,
            "station": cmd_station, "schema": cmd_schema, "repair": cmd_repair,
            "navigate": cmd_navigate, "import-gps": cmd_import_gps}


_HARD_EXIT = False   # set when HDF5 failed mid-write: its teardown at exit can then crash


def main(argv=None) -> int:
    global _HARD_EXIT
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except LabkitError as e:
        print(f"labkit {args.command}: error: {e}", file=sys.stderr)
        _HARD_EXIT = _HARD_EXIT or getattr(e, "hdf5_write_failed", False)
        return 2
    except KeyboardInterrupt:
        print(f"labkit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def entry() -> None:
    """The `labkit` command. After a failed HDF5 write (a full disk) the library's state can
    crash the interpreter's teardown; by then the table is safe, the session closed as far as
    it can be and the error printed, so the process leaves without that teardown."""
    rc = main()
    if _HARD_EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
