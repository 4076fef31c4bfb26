"""The station's instruments: station check (identify them), stop (the table to its safe state)."""
from __future__ import annotations

from labkit.core.errors import LabkitError


def add_station(sub) -> None:
    st = sub.add_parser("station", help="station file tools")
    st_sub = st.add_subparsers(dest="station_command", required=True, metavar="SUBCOMMAND")
    stc = st_sub.add_parser("check", help="validate a station file and identify its instruments",
                            epilog="exit status: 0 every instrument identified; 1 one was not, or "
                            "is not the station's; 2 a bad file; 3 the table is live (an axis "
                            "closed or turning) and no labkit process owns it: `labkit stop` "
                            "brings it to the safe state")
    stc.add_argument("file", nargs="?", help="station file (default: the built-in one)")
    stc.set_defaults(handler=cmd_station)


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

def add_stop(sub) -> None:
    sp = sub.add_parser("stop", help="bring the table to its safe state (every axis off, "
                        "interlocks open) and read it back",
                        epilog="exit status: 0 the table is safe (read back); 2 it could not be "
                        "reached, or a bad option; 3 the stop was not confirmed. A table in use by "
                        "a labkit run is stopped too (the run then ends, saying why).")
    sp.add_argument("--station", help="station file whose table to stop (default: the built-in "
                    "one, whose simulated table has nothing to stop)")
    sp.add_argument("--table", help="a VISA resource (overrides the station's table)")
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
