"""labkit run: a procedure on the bench (or in the car), recorded into a session."""
from __future__ import annotations

import signal

from labkit.cli.common import add_command, skip_teardown
from labkit.cli.values import speed, table_resource


def add_run(sub) -> None:
    r = add_command(sub, "run", help="run a procedure and record a session")
    r.add_argument("procedure", help="a procedure file, or the name of one in the lab's "
                   "procedure folder or shipped with labkit (`labkit procedures` lists them)")
    r.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    r.add_argument("--imu", help="'sim' or a serial port / pyserial URL (overrides the station)")
    r.add_argument("--table", type=table_resource, help="'sim' or a VISA resource (overrides the station)")
    r.add_argument("--gps", help="field procedures (table: none): 'sim' or the receiver's serial "
                   "port / pyserial URL (overrides the station's gps: section)")
    r.add_argument("--scenario", help="field procedures on simulators: the simulated drive, a "
                   "built-in scenario (short, thesis-route; default short) or a scenario YAML file")
    r.add_argument("--mounting", help="mounting id recorded in the session (default: M1); a "
                   "station's mounting.default_id replaces that default; the run's first lines "
                   "say which it records")
    r.add_argument("--operator", help="operator name (default: login name)")
    r.add_argument("-o", "--out", default="sessions", help="folder for the session file "
                   "(default: %(default)s)")
    r.add_argument("--speed", type=speed, help="simulators only: run the simulated clock at this "
                   "multiple of real time (1 = real time). Default: virtual time, as fast as the "
                   "simulators answer, the same data for one seed on any machine")
    r.add_argument("--seed", type=int, help="simulator seed (default: random, recorded)")
    r.add_argument("--no-calibrate", action="store_true", help="do not calibrate at the end")
    r.add_argument("--json", action="store_true", help="the end summary (status, table read-back, "
                   "data quality, calibration and verdict, session path) as one JSON document "
                   "on stdout; the text end goes to stderr")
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
    r.set_defaults(handler=cmd_run)


def _ignore(signum, frame) -> None:
    pass


def cmd_run(a) -> int:
    from labkit.procedure.runner import RunOptions, parse_sim_faults, run
    from labkit.ui import RunUI

    faults = parse_sim_faults(a.sim_fault)
    ui = RunUI(quiet=a.quiet, json_out=a.json)
    if a.watch:
        from labkit.watch.launch import start_beside
        w = start_beside(a.out)
        ui.notice(f"watch: {w.url} (live, read-only view of this run; watcher pid {w.pid})")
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
        ui.end(res)             # what the run has not said yet, and the session path last
    finally:
        for sig, old in late.items():
            signal.signal(sig, old)
    # Everything is written and closed (session, simulators, guardian, locks) and the end is
    # printed: the interpreter's teardown (numba's compiler among it, ~0.25 s) has nothing
    # left to do that anyone waits for.
    skip_teardown()
    return res.exit_code
