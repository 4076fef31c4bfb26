"""labkit registry: the calibration registry's schema, its lists and its supersessions."""
from __future__ import annotations

import json

from labkit.cli.common import add_command, add_group, registry_options
from labkit.cli.values import date_text, serial_number


def add_registry(sub) -> None:
    reg = registry_options()
    _, g_sub = add_group(sub, "registry", "calibration registry tools", "registry_command")
    add_command(g_sub, "init", parents=[reg], help="create the registry (or check it is current)")
    add_command(g_sub, "upgrade", parents=[reg], help="bring the registry's schema up to date")
    gl = add_command(g_sub, "list", parents=[reg], help="list current calibrations")
    gl.add_argument("--serial", type=serial_number, help="only this unit's calibrations")
    gl.add_argument("--since", type=date_text, help="only calibrations from this date on "
                    "(2026-03-01, or an ISO time)")
    gl.add_argument("--history", action="store_true", help="superseded results too")
    gl.add_argument("--json", action="store_true", help="a JSON list instead of a table")
    gs = add_command(g_sub, "show", parents=[reg], help="one calibration in full")
    gs.add_argument("id", type=int, help="the calibration's id (as `labkit registry list` shows)")
    gs.add_argument("--json", action="store_true", help="a JSON document instead of text")
    gx = add_command(g_sub, "supersede", parents=[reg], help="replace one result by another")
    gx.add_argument("id", type=int, help="the calibration that is replaced")
    gx.add_argument("--by", type=int, required=True, metavar="ID",
                    help="the calibration that replaces it")
    gx.add_argument("--reason", required=True, help="why, in words (kept in the registry)")
    gx.add_argument("--operator", help="who decided it (default: login name)")
    for p in g_sub.choices.values():
        p.set_defaults(handler=cmd_registry)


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
