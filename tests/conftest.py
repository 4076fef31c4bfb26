import fnmatch
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Every labkit process a test starts is this checkout's, whatever the interpreter has installed
# (a second clone, a worktree).
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
# Every labkit process a test starts keeps its lab files (the default registry, the table
# log) in a folder of this test run, never in the user's ~/.labkit.
if not os.environ.get("LABKIT_HOME"):
    import tempfile
    os.environ["LABKIT_HOME"] = tempfile.mkdtemp(prefix="labkit-home-")
PROCEDURES = ROOT / "procedures"
# pytest-timeout: the default in pyproject.toml (60 s) is for unit tests; a test marked e2e gets
# E2E_TIMEOUT_S. End to end: labkit in a subprocess, a whole run on the simulated bench, a report
# of several calibrations, Chromium. The slowest of them (a module's shared run, set up in its
# first test) takes about 2 min on a loaded two-core machine.
E2E_TIMEOUT_S = 300.0
E2E_MODULES = ("*_e2e", "test_run_*", "test_reliability_*", "test_cli*", "test_console",
               "test_engine", "test_field_run", "test_fleet", "test_gps_cli", "test_gps_import",
               "test_gps_virtual", "test_nav_loose", "test_nav_report", "test_calib_convergence",
               "test_registry_cli", "test_report_build", "test_report_fixtures",
               "test_reproducible", "test_session_import")


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if any(fnmatch.fnmatch(module, pattern) for pattern in E2E_MODULES):
            item.add_marker(pytest.mark.e2e)
        if item.get_closest_marker("e2e") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(E2E_TIMEOUT_S))


def run_labkit(*args, timeout=240, cwd=None):
    """Run the labkit command line as a user would, in a fresh interpreter."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "labkit", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd or ROOT, env=env)


@pytest.fixture
def labkit_cli():
    return run_labkit


def session_of(proc) -> Path:
    """The session path: the last line `labkit run` prints, on every exit path."""
    assert proc.stdout.strip(), proc.stderr
    path = Path(proc.stdout.strip().splitlines()[-1])
    assert path.suffix == ".h5" and path.exists(), proc.stdout + proc.stderr
    return path


def sim_commands(session) -> list:
    """(simulator time, line) of every ACL line the table simulator received during the run."""
    from labkit.session.store import SessionStore

    log = Path(SessionStore.open(session).meta["metadata"]["sim_table_log"])
    assert log.exists(), log
    out = []
    for ln in log.read_text().splitlines():
        t, _, line = ln.partition("\t")
        out.append((float(t), line.strip()))
    return out


def commands_only(lines) -> list:
    """The command lines of a simulator log, queries left out (a line with a `?` asks)."""
    return [line for _, line in lines if "?" not in line]


def commands_since(table_sim, n: int) -> list:
    """What a table simulator was told to do after its first n log lines, queries left out: a
    refused run may look at a table (to say it was left live), never change it."""
    return commands_only(list(table_sim.command_log)[n:])


def pytest_collection_finish(session):
    """Compile (or load from numba's cache) the kernels the collected tests import, before the
    first test's time limit starts: on a fresh clone that takes up to a minute of the machine,
    which is no test's fault and must not eat into a unit test's seconds."""
    if session.config.option.collectonly:
        return
    try:
        _warm_up_kernels()
    except Exception:  # noqa: BLE001 - broken kernels: the tests that use them fail by name
        pass


def _warm_up_kernels():
    if "labkit.instruments.imu400_codec" in sys.modules:
        from labkit.instruments.imu400_codec import warm_up
        warm_up()
    if "labkit.calib.filter" in sys.modules or "labkit.nav.kernels" in sys.modules:
        from labkit.calib.filter import FilterConfig, calibrate, free_integration
        from labkit.testing.synth import make_session
        data, _ = make_session(4.0, 20.0, seed=0)
        calibrate(data)                                        # kernels.run_filter
        calibrate(data, FilterConfig(static_average_s=1.0))    # kernels.run_filter_held
        free_integration(data)                                 # kernels.integrate
    if "labkit.nav.loose" in sys.modules:
        from labkit.flows.field_data import field_data_from_scenario
        from labkit.nav.loose import navigate
        navigate(field_data_from_scenario(ROOT / "tests" / "scenarios" / "field_short.yaml",
                                          seed=1))                 # loose_kernels.run_loose
