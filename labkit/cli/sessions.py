"""Session files: info, import (a raw IMU capture), import-gps (a receiver download), repair."""
from __future__ import annotations

import sys

from labkit.cli.common import add_command, dump_json, say_error, session_inputs
from labkit.cli.values import floats3
from labkit.core.errors import LabkitError
from labkit.core.status import EXIT_USAGE


def add_info(sub) -> None:
    i = add_command(sub, "info", help="summarise session files")
    i.add_argument("sessions", nargs="+", metavar="session", help="session files (.h5) or "
                   "folders of them (a glob such as sessions/*_M1.h5 is fine)")
    i.add_argument("--json", action="store_true", help="one JSON document per session, a line "
                   "each, instead of the page")
    i.set_defaults(handler=cmd_info)


def cmd_info(a) -> int:
    from labkit.session.summary import summarize, summary_document

    paths = session_inputs("info", a.sessions)
    failed = 0
    for k, path in enumerate(paths):
        try:
            text = dump_json(summary_document(path)) if a.json else summarize(path)
        except LabkitError as e:
            if len(paths) == 1:
                raise
            say_error("labkit info", str(e))
            failed += 1
            continue
        if k and not a.json:
            print()
        print(text, flush=True)
    if failed and len(paths) > 1:
        print(f"labkit info: {failed} of {len(paths)} files are not readable sessions",
              file=sys.stderr)
    return EXIT_USAGE if failed else 0


def add_import(sub) -> None:
    im = add_command(sub, "import", help="build a session from a raw IMU byte capture")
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
    im.add_argument("--table-position", type=floats3, metavar="OUTER,MIDDLE,INNER",
                    help="table angles in degrees (default 0,0,0)")
    im.add_argument("--table-rate", type=floats3, metavar="OUTER,MIDDLE,INNER",
                    help="table rates in deg/s (default 0,0,0)")
    im.add_argument("--label", help="label of the record segment (default: imported)")
    im.add_argument("--mounting", help="mounting id recorded in the session (default: import)")
    im.add_argument("-o", "--out", default="sessions", help="folder for the session file "
                    "(default: %(default)s)")
    im.add_argument("--no-table", action="store_true",
                    help="a field capture (IMU in a vehicle): no table, no segment")
    im.add_argument("--start-utc", metavar="TIME",
                    help="start of the capture, ISO 8601 (UTC unless it carries an offset, "
                    "e.g. 2006-11-20T11:31:02-03:00; default: the file's modification time)")
    im.set_defaults(handler=cmd_import)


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
        from labkit.procedure.station_units import check_station_units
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
    from labkit.calib.unit_model import unit_model
    from labkit.flows.calibrate import compensate_session
    from labkit.session.store import SessionStore

    ref = unit_model(station, SessionStore.open(path, lazy_imu=True, results=False).imu_serial)
    if ref is not None:
        prov = compensate_session(path, ref)
        print(f"compensated samples recorded (imu_compensated/) with the model "
              f"{prov['model_file']} (sha256 {prov['model_sha256'][:12]})", file=sys.stderr)


def add_import_gps(sub) -> None:
    ig = add_command(sub, "import-gps", help="add a GPS receiver download to a closed session")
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
    ig.set_defaults(handler=cmd_import_gps)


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


def add_repair(sub) -> None:
    rep = add_command(sub, "repair", help="make a crashed session file readable by every tool")
    rep.add_argument("session", help="session file (.h5)")
    rep.set_defaults(handler=cmd_repair)


def cmd_repair(a) -> int:
    from labkit.session.repair import repair_session

    print(repair_session(a.session))
    return 0
