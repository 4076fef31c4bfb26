"""Procedure tools: check (the plan a run would send), procedures (those found by name), schema."""
from __future__ import annotations

import json
import os

from labkit.cli.common import add_command, dump_json, warn, write_output
from labkit.core.errors import LabkitError


def add_check(sub) -> None:
    c = add_command(sub, "check", help="validate a procedure and print its plan: every command "
                    "the run will send")
    c.add_argument("procedure", help="a procedure file or name (as for run)")
    c.add_argument("--station", help="station file (default: built-in LABSIM with simulators)")
    c.add_argument("--scenario", help="field procedures: fit the records to this simulated drive "
                   "(built-in name or scenario file)")
    c.add_argument("--json", action="store_true", help="the plan as one JSON document: every "
                   "step with its procedure line, durations and the lines it sends")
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
    note = _design_note(plan, station)
    if a.json:
        print(dump_json(plan_document(plan, note)))
        return 0
    print(format_plan(plan))
    if note:
        print(f"# {note}")
    return 0


def plan_document(plan, design_note: str | None) -> dict:
    """`labkit check --json`: what format_plan prints, as data."""
    import dataclasses

    st = plan.station
    return {
        "procedure": {"name": plan.name, "path": plan.procedure_path,
                      "sha256": plan.procedure_sha256, "description": plan.description},
        "station": {"name": st.site.name, "file": st.source_path,
                    "simulated_imu": st.is_simulated_imu, "simulated_table": st.is_simulated_table},
        "table": plan.table, "scenario": plan.scenario,
        "imu": {"mode": plan.imu_mode, "rate_hz": plan.imu_rate_hz},
        "start_acl": list(plan.start_acl), "limit_queries": list(plan.limit_queries),
        "steps": [{"kind": s.kind, **dataclasses.asdict(s)} for s in plan.steps],
        "safe_stop_acl": list(plan.safe_stop_acl),
        "expected_s": plan.total_duration_s, "worst_s": plan.worst_duration_s,
        "design_note": design_note,
    }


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
    pr = add_command(sub, "procedures", help="list the procedures labkit finds by name")
    pr.add_argument("--station", help="station file whose procedures_dir is searched first")
    pr.add_argument("--json", action="store_true", help="a JSON list (name, summary, path, "
                    "source) instead of the table")
    pr.set_defaults(handler=cmd_procedures)


def cmd_procedures(a) -> int:
    from labkit.core.station import load_station
    from labkit.procedure.resolve import list_procedures

    station = load_station(a.station)
    lab = station.procedures_dir
    if lab and not os.path.isdir(os.path.expanduser(lab)):
        warn("procedures", f"the station's procedures_dir {lab} is not a folder")
    entries = list_procedures(lab)
    if a.json:
        print(json.dumps([{"name": e.name, "summary": e.summary, "path": str(e.path),
                           "source": e.source} for e in entries]))
        return 0
    width = max((len(e.name) for e in entries), default=0)
    for e in entries:
        print(f"{e.name:<{width}}  {e.summary}")
        print(f"{'':<{width}}  {e.path} ({e.source})")
    if not entries:
        print("no procedures found")
    return 0


def add_schema(sub) -> None:
    sc = add_command(sub, "schema", help="write the procedure JSON Schema (for editors)")
    sc.add_argument("-o", "--out", help="file to write (default: standard output)")
    sc.set_defaults(handler=cmd_schema)


def cmd_schema(a) -> int:
    from labkit.procedure.schema import json_schema

    text = json.dumps(json_schema(), indent=2)
    if a.out:
        write_output(a.out, text + "\n")
        print(a.out)
    else:
        print(text)
    return 0
