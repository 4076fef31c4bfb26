"""Procedure tools: check (the plan a run would send), procedures (those found by name), schema."""
from __future__ import annotations

import json
import os

from labkit.cli.common import warn
from labkit.core.errors import LabkitError


def add_check(sub) -> None:
    c = sub.add_parser("check", help="validate a procedure and print its plan: every command the "
                       "run will send")
    c.add_argument("procedure", help="a procedure file or name (as for run)")
    c.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    c.add_argument("--scenario", help="field procedures: fit the records to this simulated drive "
                   "(built-in name or scenario file)")
    c.set_defaults(handler=cmd_check)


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

def add_procedures(sub) -> None:
    pr = sub.add_parser("procedures", help="list the procedures labkit finds by name")
    pr.add_argument("--station", help="station file whose procedures_dir is searched first")
    pr.set_defaults(handler=cmd_procedures)


def cmd_procedures(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.resolve import list_procedures

    station = load_station(a.station)
    lab = station.procedures_dir
    if lab and not os.path.isdir(os.path.expanduser(lab)):
        warn("procedures", f"the station's procedures_dir {lab} is not a folder")
    entries = list_procedures(lab)
    width = max((len(e.name) for e in entries), default=0)
    for e in entries:
        print(f"{e.name:<{width}}  {e.summary}")
        print(f"{'':<{width}}  {e.path} ({e.source})")
    if not entries:
        print("no procedures found")
    return 0

def add_schema(sub) -> None:
    sc = sub.add_parser("schema", help="write the procedure JSON Schema (for editors)")
    sc.add_argument("-o", "--out", help="file to write (default: standard output)")
    sc.set_defaults(handler=cmd_schema)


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
