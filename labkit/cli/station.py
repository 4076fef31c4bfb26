"""The station's instruments: station check (identify them), stop (the table to its safe state)."""
from __future__ import annotations

from labkit.cli.common import add_command, add_group, dump_json
from labkit.cli.values import table_resource
from labkit.core.errors import LabkitError


def add_station(sub) -> None:
    _, st_sub = add_group(sub, "station", "station file tools", "station_command")
    stc = add_command(st_sub, "check", help="validate a station file and identify its instruments")
    stc.add_argument("--station", help="station file (default: the built-in one)")
    stc.add_argument("file", nargs="?", metavar="STATION", help="the station file, as --station "
                     "(the older form, still accepted)")
    stc.add_argument("--json", action="store_true", help="one JSON document: the station as "
                     "loaded, each instrument's identification line and the verdict")
    stc.set_defaults(handler=cmd_station)


def cmd_station(a) -> int:
    from labkit.core.station import load_station, station_report
    from labkit.core.status import EXIT_TABLE_UNSAFE
    from labkit.procedure.identify import identify_station, look_first

    if a.file is not None and a.station is not None and a.file != a.station:
        raise LabkitError(f"two station files: {a.file} and --station {a.station}; give one")
    station = load_station(a.station if a.station is not None else a.file)
    live = look_first(station)                  # a live table is said before anything else
    if live.first and not a.json:
        print(live.first)
    report = station_report(station)
    if not a.json:
        print(report)
    lines = identify_station(station, skip_table=live.owned) + live.lines
    status = (EXIT_TABLE_UNSAFE if live.first else
              1 if any("not identified" in ln or "MISMATCH" in ln for ln in lines) else 0)
    if a.json:
        print(dump_json({"file": station.source_path, "table_live": live.first or None,
                         "report": report.splitlines(), "identification": lines,
                         "exit_status": status, "station": station.model_dump(mode="json")}))
    else:
        for line in lines:
            print(line)
    return status


def add_stop(sub) -> None:
    sp = add_command(sub, "stop", help="bring the table to its safe state (every axis off, "
                     "interlocks open) and read it back",
                     description="Bring the table to its safe state (every axis off, interlocks "
                     "open) and read it back. A table in use by a labkit run is stopped too (the "
                     "run then ends, saying why).")
    sp.add_argument("--station", help="station file whose table to stop (default: the built-in "
                    "one, whose simulated table has nothing to stop)")
    sp.add_argument("--table", type=table_resource, help="a VISA resource (overrides the station's table)")
    sp.set_defaults(handler=cmd_stop)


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
        if a.quiet:
            return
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
