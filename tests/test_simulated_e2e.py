"""A run recorded through `labkit sim`'s addresses, given to `labkit run` as real instruments:
the instruments' own identities mark the session simulated in `labkit info`, the report and the
registry, though nothing on the command line said so."""
import json

import pytest

from conftest import PROCEDURES, run_labkit, session_of
from labkit.cli import main
from labkit.sim.serve import SimConfig, start_in_process


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One short run (1 s warm-up, 4 s record) on simulators reached by address, as `labkit sim`
    serves them (in this process, on a wall clock), then calibrated into a registry."""
    tmp = tmp_path_factory.mktemp("simorigin")
    proc = tmp / "short.yaml"
    proc.write_text((PROCEDURES / "static_133hz.yaml").read_text()
                    .replace("duration_s: 600", "duration_s: 4").replace("duration_s: 30",
                                                                         "duration_s: 1"))
    with start_in_process(SimConfig(speed=1.0, seed=3)) as h:
        run = run_labkit("run", proc, "--imu", h.imu_port, "--table", h.table_resource,
                         "--out", tmp / "sessions", "--no-calibrate", cwd=tmp)
    assert run.returncode == 0, run.stdout + run.stderr
    url = f"sqlite:///{tmp / 'registry.sqlite'}"
    path = session_of(run)
    assert main(["calibrate", str(path), "--store", "--registry", url]) == 0
    return {"path": path, "url": url, "tmp": tmp, "run": run}


def test_the_session_says_what_answered(recorded):
    from labkit.session.store import SessionStore

    meta = SessionStore.open(recorded["path"]).meta
    assert meta["simulated"] is True
    by = meta["metadata"]["simulated_by"]
    assert set(by) == {"IMU", "table"} and all("labkit simulator" in v for v in by.values())
    assert meta["metadata"]["sim_seed"] is None          # the run started no simulator itself


def test_info_says_simulated(recorded, capsys):
    assert main(["info", str(recorded["path"])]) == 0
    out = capsys.readouterr().out
    assert "simulated (IMU, table identified as labkit simulator)" in out
    assert "real instruments" not in out


def test_the_registry_lists_it_as_simulated(recorded, capsys):
    assert main(["registry", "list", "--registry", recorded["url"]]) == 0
    head, row = capsys.readouterr().out.splitlines()
    assert head.split()[4] == "data" and row.split()[4] == "SIMULATED", (head, row)
    assert main(["registry", "show", "1", "--registry", recorded["url"]]) == 0
    out = capsys.readouterr().out
    assert "table identified as 'ACUTRONIC,ACL3000 (labkit simulator)," in out
    assert main(["registry", "list", "--registry", recorded["url"], "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["simulated"] is True and set(row["simulated_by"]) == {"IMU", "table"}


def test_the_report_marks_it_simulated(recorded, capsys):
    out = recorded["tmp"] / "report"
    assert main(["report", str(recorded["path"]), "-o", str(out)]) == 0
    capsys.readouterr()
    doc = json.loads((out / "summary.json").read_text())
    assert doc["any_simulated"] is True and doc["sessions"][0]["simulated"] is True
    html = (out / "index.html").read_text()
    assert 'id="simulated-banner"' in html and "SIMULATED" in html
