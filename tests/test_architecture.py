"""The floors stand the right way up: a package imports only from the floors below it.

core -> instruments -> sim -> session -> nav -> calib -> procedure -> report -> registry -> watch
-> flows,
with the command line and the test doubles on top. sim and instruments meet only through the codecs (the
pure encoders a simulator needs to speak the protocol); core imports nothing of labkit outside
itself. Read from the source (ast), so an import hidden in a function counts too.
"""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "labkit"
FLOORS = ["core", "instruments", "sim", "session", "nav", "calib", "procedure", "report",
          "registry", "watch", "flows"]
TOP = {"cli", "ui", "testing", "__main__"}
GROUND = "__init__"          # labkit/__init__.py: the version string, importing nothing
CODECS = {"labkit.instruments.imu400_codec", "labkit.instruments.imu400_frame",
          "labkit.instruments.nmea_codec", "labkit.instruments.gps_fix", "labkit.instruments.protocols"}


def _modules():
    for p in sorted(ROOT.rglob("*.py")):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        yield ".".join(parts), p


def _imports(path: pathlib.Path):
    """Every labkit module a file imports (a `from labkit.x import y` counts labkit.x.y when y
    is a module, labkit.x otherwise)."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("labkit"):
                    yield a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("labkit"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                yield sub if (ROOT.parent / (sub.replace(".", "/") + ".py")).exists() else node.module


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


EDGES = sorted({(m, t) for m, p in _modules() for t in _imports(p) if _room(m) != _room(t)})


def test_every_package_is_on_a_floor():
    rooms = {_room(m) for m, _ in _modules()}
    assert rooms <= set(FLOORS) | TOP | {GROUND}, rooms - set(FLOORS) - TOP
    assert not [d for s, d in EDGES if _room(s) == GROUND]


@pytest.mark.parametrize("src, dst", EDGES)
def test_no_import_goes_up_a_floor(src, dst):
    a, b = _room(src), _room(dst)
    if a in TOP or b == GROUND:
        return
    assert b not in TOP, f"{src} imports {dst}, which sits above every floor"
    assert FLOORS.index(b) < FLOORS.index(a), f"{src} ({a}) imports {dst} ({b}) from above"
    if (a, b) == ("sim", "instruments"):
        assert dst in CODECS, f"{src}: a simulator may use an instrument's codec, not {dst}"


def test_core_imports_nothing_above_itself_and_drivers_never_the_simulators():
    core_out = [(s, d) for s, d in EDGES if _room(s) == "core"]
    assert core_out == []
    assert not [(s, d) for s, d in EDGES if _room(s) == "instruments" and _room(d) == "sim"]
    assert not [(s, d) for s, d in EDGES if _room(s) == "session" and _room(d) == "calib"]


# What could touch an instrument, start a simulator or write a session: the live view reads
# session files and compiles plans, and imports none of these (read-only by construction).
NOT_FOR_THE_WATCHER = (
    "labkit.instruments.acutrol", "labkit.instruments.imu400", "labkit.instruments.ashtech_z12",
    "labkit.instruments.nmea_gps", "labkit.instruments.serial_stream",
    "labkit.instruments.guardian", "labkit.instruments.locks", "labkit.sim.serve",
    "labkit.sim.lockstep", "labkit.procedure.runner", "labkit.procedure.engine",
    "labkit.procedure.field_run", "labkit.procedure.acquisition", "labkit.procedure.telemetry",
    "labkit.session.writer", "labkit.session.repair", "labkit.session.importer",
    "labkit.session.gps_import", "labkit.registry")


def test_the_watcher_imports_no_driver_runner_or_writer():
    got = [(s, d) for s, d in EDGES if _room(s) == "watch" and d.startswith(NOT_FOR_THE_WATCHER)]
    assert got == []
    assert ("labkit.watch.follow", "labkit.session.peek") in EDGES      # it does read sessions


def test_the_graph_is_not_empty():
    """The test reads what it claims to: the engine's known imports are among the edges."""
    assert ("labkit.procedure.engine", "labkit.procedure.acquisition") not in EDGES   # same room
    assert ("labkit.procedure.engine", "labkit.core.clock") in EDGES
    assert ("labkit.sim.imu400", "labkit.instruments.imu400_codec") in EDGES


# The nevers beside the order, each a rule over (importer, imported) module pairs.
def numerics_reaching_out(edges):
    """calib and nav are numerics over arrays: no simulator, session file, procedure or
    registry (reading a session, simulating a drive, storing a result belong to labkit.flows)."""
    return [(s, d) for s, d in edges if _room(s) in ("calib", "nav")
            and _room(d) in ("sim", "session", "procedure", "registry")]


def drivers_reaching_simulators(edges):
    return [(s, d) for s, d in edges if _room(s) == "instruments" and _room(d) == "sim"]


def registry_users_below_the_flows(edges):
    """The registry is written and read by use cases only: flows and the command line."""
    return [(s, d) for s, d in edges if _room(d) == "registry"
            and _room(s) not in ("registry", "flows", "cli", "testing")]


NEVERS = (numerics_reaching_out, drivers_reaching_simulators, registry_users_below_the_flows)


@pytest.mark.parametrize("rule", NEVERS, ids=lambda r: r.__name__)
def test_no_never_is_broken(rule):
    assert rule(EDGES) == []


@pytest.mark.parametrize("rule, edge", [
    (numerics_reaching_out, ("labkit.calib.run", "labkit.session.store")),
    (numerics_reaching_out, ("labkit.nav.field", "labkit.sim.vehicle")),
    (drivers_reaching_simulators, ("labkit.instruments.imu400", "labkit.sim.imu400")),
    (registry_users_below_the_flows, ("labkit.report.build", "labkit.registry.store")),
], ids=lambda x: x.__name__ if callable(x) else f"{x[0]}->{x[1]}")
def test_each_never_catches_a_deliberate_breach(rule, edge):
    """The rules are not vacuous: the graph with one forbidden edge added fails each."""
    assert rule(EDGES + [edge]) == rule(EDGES) + [edge]
