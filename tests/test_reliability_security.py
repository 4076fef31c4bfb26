"""Security: simulators listen on 127.0.0.1 only, YAML is safe-loaded (a tag never runs code),
no input is evaluated, and no session file is overwritten. (A demand beyond the station's
envelope never reaches the table: the plan compiler refuses it, tests/test_plan.py, and a run of
such a procedure sends nothing, tests/test_reliability_fuzz.py.)
"""
import ast
import sys
from datetime import datetime, timezone
from pathlib import Path

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import fuzz as fc  # noqa: E402

from labkit.core.errors import SessionError  # noqa: E402
from labkit.sim.acutrol import TableSimulator  # noqa: E402
from labkit.core.clock import SimClock  # noqa: E402
from labkit.sim.serve import SimConfig, start_in_process  # noqa: E402
from labkit.sim.world import World  # noqa: E402


pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def bench():
    with start_in_process(SimConfig(speed=1.0, seed=6)) as h:
        yield h


def test_table_simulator_listens_on_loopback_only(bench):
    assert bench.table_resource.startswith("TCPIP0::127.0.0.1::")
    port = int(bench.table_resource.split("::")[2])
    bound = [s for s in (bench.table_sim._server,) if s is not None]
    assert bound and bound[0].getsockname() == ("127.0.0.1", port)
    with pytest.raises(ValueError, match="loopback"):
        TableSimulator(World(clock=SimClock()), host="0.0.0.0")


def test_imu_simulator_is_a_local_pseudo_terminal(bench):
    assert bench.imu_port.startswith("/dev/pts/")


@pytest.mark.parametrize("tag", [
    "!!python/object/apply:os.system ['touch {marker}']",
    "!!python/object/new:os.system ['touch {marker}']",
    "!!python/name:os.system",
])
def test_yaml_tags_never_run_code(tmp_path, bench, tag):
    marker = tmp_path / "ran"
    body = tag.format(marker=marker)
    for case in (fc.BadInput("tag", f"name: fz\nsteps:\n  - servo: on\n  - wait: {body}\n",
                             line=4, field="steps[1]"),
                 fc.BadInput("tag", fc.FAULT_PROCEDURE.read_text(), f"site: {body}\n", "station",
                             line=1, field="")):
        r = fc.check_rejected(case, bench, tmp_path / "work")
        assert r["sent"] == 0 and "Traceback" not in r["message"], r
        assert r["message"].startswith("labkit run: error: "), r
        assert not marker.exists(), "a YAML tag ran a command"


FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}
FORBIDDEN_ATTRS = {("yaml", "load"), ("yaml", "unsafe_load"), ("yaml", "full_load"),
                   ("pickle", "load"), ("pickle", "loads"), ("marshal", "loads"),
                   ("os", "system")}


def test_no_input_is_evaluated_anywhere_in_labkit():
    found = []
    for path in sorted((ROOT / "labkit").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} {f.id}()")
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) \
                    and (f.value.id, f.attr) in FORBIDDEN_ATTRS:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} {f.value.id}.{f.attr}()")
            if any(k.arg == "shell" and getattr(k.value, "value", False) is True for k in node.keywords):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} shell=True")
    assert found == []


def test_a_session_file_is_never_overwritten(tmp_path):
    from labkit.session.writer import SessionWriter

    start = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    kw = dict(start_utc=start, procedure_name="p", imu_serial=7, mounting_id="M1",
              metadata={"imu_mode": "continuous", "nominal_rate_hz": 133.0},
              procedure_text="name: p\n", station_yaml="{}\n")
    first = SessionWriter.create(tmp_path, **kw)
    first.close("completed", "first")
    before = Path(first.path).read_bytes()
    second = SessionWriter.create(tmp_path, **kw)
    second.close("completed", "second")
    assert second.path != first.path and Path(first.path).read_bytes() == before
    with pytest.raises(SessionError, match="not overwriting"):
        SessionWriter.create(tmp_path, on_exists="error", **kw)
    assert Path(first.path).read_bytes() == before
