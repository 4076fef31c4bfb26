"""Fleet work on dask.distributed: local and cluster runs agree, a dead worker's job is run
again, a bad item fails alone, and the commands take --workers / --scheduler."""
import json
import os
import pathlib
import shutil
import sys

import numpy as np
import pytest

from labkit.core import fleet
from labkit.cli import main
from labkit.core.errors import SessionError
from test_report_support import NOMINAL_ACCEL, NOMINAL_GYRO, write_session

fleet.send_by_value(__name__)         # the workers cannot import tests/


def square(x):
    return x * x


def fails_on_three(x):
    if x == 3:
        raise SessionError(f"session{x}.h5: broken")
    if x == 4:
        raise ZeroDivisionError("a bug")
    return x


def dies_once(marker: str):
    """Kills its worker process the first time (leaving its pid in the marker), then succeeds."""
    p = pathlib.Path(marker)
    if not p.exists():
        p.write_text(str(os.getpid()))
        os._exit(17)
    return {"killed_pid": int(p.read_text()), "pid": os.getpid()}


@pytest.fixture(scope="module")
def cluster():
    with fleet.client(fleet.FleetOptions(workers=2)) as c:
        yield c


@pytest.fixture(scope="module")
def three_sessions(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet")
    return [write_session(out, rate_hz=20.0, duration_s=20.0, accel_bias=NOMINAL_ACCEL,
                          gyro_drift=NOMINAL_GYRO, mounting=f"M{k}", seed=k, day=k)
            for k in range(3)]


def test_the_local_cluster_listens_on_loopback_only(cluster):
    info = cluster.scheduler_info()
    assert info["address"].startswith("tcp://127.0.0.1:")
    assert len(info["workers"]) == 2
    assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
    assert all(w["nthreads"] == 1 for w in info["workers"].values())


def test_cluster_and_local_runs_give_the_same_outcomes_in_order(cluster):
    local = fleet.run(fails_on_three, range(6))
    remote = fleet.run(fails_on_three, range(6), dask_client=cluster)
    for lo, re in zip(local, remote):
        assert (lo.item, lo.value, lo.error, lo.unexpected) == (re.item, re.value, re.error, re.unexpected)
    assert [o.value for o in remote if o.ok] == [0, 1, 2, 5]
    assert remote[3].error == "session3.h5: broken" and not remote[3].unexpected
    assert remote[4].unexpected and "4: unexpected ZeroDivisionError: a bug" == remote[4].error
    assert "Traceback" in remote[4].detail


def test_a_job_that_kills_its_worker_is_run_again(cluster, tmp_path):
    marker = tmp_path / "killed-once"
    seen = []
    (out,) = fleet.run(dies_once, [str(marker)], dask_client=cluster, on_outcome=seen.append)
    assert out.ok, out.error
    assert out.value["killed_pid"] != out.value["pid"]     # the second run was another process
    assert seen == [out]
    assert fleet.run(square, range(4), dask_client=cluster)[3].value == 9   # cluster still whole


@pytest.mark.parametrize("kwargs, what", [
    (dict(workers=2, scheduler="tcp://127.0.0.1:8786"), "not both"),
    (dict(workers=0), "at least 1"),
    (dict(scheduler="127.0.0.1:8786"), "expected tcp://HOST:PORT"),
])
def test_bad_fleet_options_are_clear_errors(kwargs, what):
    with pytest.raises(fleet.FleetError, match=what):
        fleet.FleetOptions(**kwargs)


def test_an_unreachable_scheduler_is_one_clear_line(three_sessions, capsys):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                                 # nothing listens there now
    rc = main(["calibrate", three_sessions[0], "--scheduler", f"tcp://127.0.0.1:{port}",
               "--scheduler-timeout", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"cannot reach the dask scheduler tcp://127.0.0.1:{port}" in err


def test_calibrate_on_a_cluster_reports_the_good_sessions_and_names_the_bad(
        cluster, three_sessions, tmp_path, capsys):
    from test_calib_session import write_session as write_unsegmented

    bad = str(write_unsegmented(tmp_path / "bad", with_segment=False))
    paths = [three_sessions[0], bad, three_sessions[1]]
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    rc = main(["calibrate", "--json", "--store", "--registry", url, *paths,
               "--scheduler", cluster.scheduler.address])
    out, err = capsys.readouterr()
    assert rc == 4                   # read, nothing to calibrate: a failed calibration
    docs = [json.loads(ln) for ln in out.splitlines()]
    assert sorted(d["session"] for d in docs) == sorted([three_sessions[0], three_sessions[1]])
    assert [ln for ln in err.splitlines() if "error" in ln] == [
        f"labkit calibrate: error: {os.path.abspath(bad)}: no record segment to calibrate "
        "(status completed)"]
    rc = main(["registry", "list", "--registry", url, "--json"])
    rows = json.loads(capsys.readouterr().out)
    assert sorted(r["session_path"] for r in rows) == sorted(
        str(pathlib.Path(p).resolve()) for p in (three_sessions[0], three_sessions[1]))
    local = [main(["calibrate", "--json", p]) for p in three_sessions[:2]]
    assert local == [0, 0]
    serial_docs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    by_session = {d["session"]: d for d in docs}
    assert [by_session[d["session"]] for d in serial_docs] == serial_docs     # same numbers


def test_calibrate_with_its_own_local_cluster(three_sessions, capsys, monkeypatch):
    monkeypatch.setattr(fleet, "MIN_JOBS_PER_WORKER", 1)     # three jobs make a cluster here
    monkeypatch.setattr(fleet, "usable_cpus", lambda: 2)
    rc = main(["calibrate", "--json", *three_sessions, "--workers", "2"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert sorted(json.loads(ln)["session"] for ln in out.splitlines()) == sorted(three_sessions)
    assert "note" not in err, err


def test_a_fleet_too_small_for_its_workers_runs_here_and_says_so(three_sessions, capsys,
                                                                 monkeypatch):
    def no_cluster(options):
        raise AssertionError("a local cluster was started for three jobs")

    monkeypatch.setattr(fleet, "client", no_cluster)
    rc = main(["calibrate", "--json", *three_sessions, "--workers", "2"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert sorted(json.loads(ln)["session"] for ln in out.splitlines()) == sorted(three_sessions)
    assert err.splitlines() == [
        "labkit calibrate: note: --workers 2: 3 jobs run in this process, one after another (a "
        f"local cluster repays its start-up from {fleet.MIN_JOBS_PER_WORKER} jobs a worker)"]


@pytest.mark.parametrize("workers, jobs, cpus, fitted, said", [
    (2, 16, 2, 2, None),                         # enough of both: as asked
    (2, 15, 2, None, "15 jobs run in this process"),
    (4, 100, 2, 2, "100 jobs on 2 workers (2 cores here)"),
    (4, 24, 8, 3, "24 jobs on 3 workers (a local cluster repays"),
    (8, 8, 1, None, "8 jobs run in this process, one after another (1 core here)"),
    (1, 3, 2, 1, None),                          # one worker asked for: the user's choice
])
def test_a_local_cluster_is_fitted_to_the_jobs_and_the_cores(workers, jobs, cpus, fitted, said):
    fit, note = fleet.fit_to_jobs(fleet.FleetOptions(workers=workers), jobs, cpus=cpus)
    assert fit.workers == fitted and fit.distributed == (fitted is not None)
    assert (note is None) if said is None else (said in note), note
    assert fleet.fit_to_jobs(fleet.FleetOptions(scheduler="tcp://h:1"), 1, cpus=1)[1] is None


def test_report_calibrates_missing_results_on_the_cluster(cluster, three_sessions, tmp_path, capsys):
    copies = []
    for p in three_sessions[:2]:
        (tmp_path / "s").mkdir(exist_ok=True)
        copies.append(shutil.copy(p, tmp_path / "s"))
    rc = main(["report", *copies, "-o", str(tmp_path / "r"), "--scheduler", cluster.scheduler.address])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "r" / "summary.json").read_text())
    for s in doc["sessions"]:
        from labkit.flows.calibrate import calibrate_session
        here = calibrate_session(s["path"], store=False, reuse=False).to_json_dict(s["path"])
        assert s["calibration"]["accel_bias"] == here["accel_bias"]
        assert s["plots"]["convergence"]                # history came back from the worker


def test_the_validation_monte_carlo_gives_the_same_numbers_on_a_cluster(cluster):
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "validation"))
    import nees

    here = nees.run_campaign(4, duration_s=20.0, rate_hz=20.0, seed=3)
    there = nees.run_campaign(4, duration_s=20.0, rate_hz=20.0, seed=3, dask_client=cluster)
    assert here["nees_per_run"] == there["nees_per_run"]
    assert np.allclose(here["rms_error"], there["rms_error"], rtol=0, atol=0)


def test_a_job_the_workers_cannot_load_fails_alone_instead_of_stalling(cluster):
    import types

    mod = types.ModuleType("labkit_client_only")      # exists in this process only
    exec("def double(x):\n    return 2 * x\n", mod.__dict__)
    sys.modules[mod.__name__] = mod
    try:
        (out,) = fleet.run(mod.double, [21], dask_client=cluster)
    finally:
        del sys.modules[mod.__name__]
    assert not out.ok and out.item == 21
    assert "the worker cannot load this job" in out.error and "labkit_client_only" in out.error
