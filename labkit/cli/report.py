"""Reports: across sessions and mountings (report), one unit over time (history)."""
from __future__ import annotations

import json
import os
import sys

from labkit.cli.common import (add_command, dump_json, registry_options, registry_url,
                               say_error, session_inputs)
from labkit.cli.values import date_text, fraction, name_limit, serial_number, sigma_deg
from labkit.core import fleet
from labkit.core.errors import LabkitError


def add_report(sub) -> None:
    reg = registry_options()
    rp = add_command(sub, "report", help="report across sessions and mountings", parents=[reg])
    rp.add_argument("sessions", nargs="*", help="session files or folders of them (a glob such as "
                    "sessions/* is fine: other files are skipped with a warning), or --serial")
    rp.add_argument("-o", "--out", required=True, help="folder to write the report into")
    rp.add_argument("--serial", type=serial_number, help="take the sessions of this unit's current "
                    "results from the registry")
    rp.add_argument("--since", type=date_text, help="with --serial: calibrations from this date on")
    rp.add_argument("--store", action="store_true",
                    help="record the report and its calibrations in the registry")
    fleet.add_arguments(rp)
    rp.add_argument("--include-incomplete", action="store_true",
                    help="pool runs that did not complete, or recorded less than the procedure "
                    "asked, into the repeatability analysis (default: listed apart)")
    rp.add_argument("--min-record-fraction", type=fraction, default=None, metavar="F",
                    help="fraction of the procedure's record time a run must hold to count as "
                    "complete (default 0.9)")
    rp.add_argument("--tilt-sigma", type=sigma_deg, metavar="DEG",
                    help="mounting tilt 1-sigma (deg) for every session, replacing theirs")
    rp.add_argument("--heading-sigma", type=sigma_deg, metavar="DEG",
                    help="mounting heading 1-sigma (deg) for every session, likewise")
    rp.add_argument("--recalibrate", action="store_true",
                    help="calibrate every session afresh (warm starts too) instead of using "
                    "the results stored in it; nothing is written to the sessions")
    rp.set_defaults(handler=cmd_report)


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
    url = registry_url(a) if (a.store or a.serial is not None) else None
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
        say_error("labkit report", err if s["path"] in err else f"{s['path']}: {err}")
    if a.store:
        from labkit import registry
        rid, n = registry.record_report_folder(url, a.out, index, sessions)
        print(f"registered as report {rid} ({n} calibration(s) of its sessions registered)")
    return 2 if failed else 0


def add_history(sub) -> None:
    reg = registry_options()
    h = add_command(sub, "history", help="one unit's calibrations over time, from the registry",
                    parents=[reg])
    h.add_argument("serial", type=serial_number, help="the unit's serial number")
    h.add_argument("-o", "--out", help="write index.html, history.csv/json and plots here")
    h.add_argument("--limit", type=name_limit, action="append", default=[], metavar="NAME=LIMIT",
                   help="absolute pass limit on |value| of an estimate (accel_bias_x) or a "
                   "quantity (accel_bias), in its unit, repeatable; default: the unit's pass "
                   "limits (--station's, else its newest session's station, else the data sheet)")
    h.add_argument("--store", action="store_true", help="record the history report built")
    h.add_argument("--json", action="store_true", help="the history as one JSON document (what "
                   "history.json holds) instead of the table")
    h.set_defaults(handler=cmd_history)


def cmd_history(a) -> int:
    from labkit import registry
    from labkit.registry.history import HistoryOptions, build_history, format_history, history_doc

    url = registry_url(a)
    opts = HistoryOptions(absolute_limits=dict(a.limit), station=a.station)
    if a.out:
        doc = build_history(url, a.serial, a.out, opts)
    else:
        if a.store:
            raise LabkitError("--store records a history report: give -o DIR")
        doc = history_doc(registry.calibrations(url, a.serial), a.serial, opts)
    if a.json:
        print(dump_json(doc))
    else:
        print(format_history(doc))
    if a.out:
        print(doc["index"], file=sys.stderr if a.json else sys.stdout)
        if a.store:
            rid = registry.record_report(url, a.out, doc["index"], [
                {"session_path": c["session_path"], "session_sha256": c["session_sha256"],
                 "calibration_id": c["id"]} for c in doc["calibrations"]], kind="history")
            print(f"registered as report {rid}", file=sys.stderr if a.json else sys.stdout)
    return 0
