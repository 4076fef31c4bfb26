"""`labkit calibrate/report --store`, `labkit registry ...` and `labkit history`, in process,
on SQLite and PostgreSQL."""
import csv
import json
import os
import pathlib
import shutil

import numpy as np
import pytest

from labkit.cli import main
from registry_support import registry_url  # noqa: F401 - fixture
from test_report_support import NOMINAL_ACCEL, NOMINAL_GYRO, SERIAL, write_session

AGING_MPS2_PER_YEAR = 0.08          # injected into accel_bias_x
DAYS = (0, 45, 100, 150, 210, 260)


@pytest.fixture(scope="module")
def aging_sessions(tmp_path_factory):
    """Six calibrations of one unit over 260 days whose x accelerometer bias ages linearly
    (60 s static records at 20 Hz: 1-sigma about 0.006 m/s^2, so the injected 0.057 m/s^2 of
    aging stands well out of the noise); each stored calibration is made once here."""
    out = tmp_path_factory.mktemp("aging")
    paths = []
    for k, day in enumerate(DAYS):
        accel = NOMINAL_ACCEL + np.array([AGING_MPS2_PER_YEAR * day / 365.25, 0, 0])
        p = write_session(out, rate_hz=20.0, duration_s=60.0, accel_bias=accel,
                          gyro_drift=NOMINAL_GYRO, mounting=f"M{k % 3 + 1}", seed=40 + k, day=day)
        paths.append(p)
    assert main(["calibrate", *paths]) == 0          # results now stored in the files
    return paths


@pytest.fixture
def sessions(aging_sessions, tmp_path):
    """Copies, so that a test may store into them."""
    (tmp_path / "s").mkdir()
    return [shutil.copy(p, tmp_path / "s") for p in aging_sessions]


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_calibrate_store_registers_each_result_once(registry_url, sessions, capsys):
    rc, out, err = run(capsys, "calibrate", *sessions[:3], "--store", "--registry", registry_url)
    assert rc == 0, err
    assert [ln.split(": ")[-1] for ln in out.splitlines() if "registered" in ln] == [
        f"registered as calibration {i}" for i in (1, 2, 3)]
    rc, out, err = run(capsys, "calibrate", *sessions[:2], "--json", "--store", "--registry", registry_url)
    docs = [json.loads(ln) for ln in out.splitlines()]
    assert rc == 0 and [d["session"] for d in docs] == sessions[:2]
    assert "already registered as calibration 1" in err
    rc, out, err = run(capsys, "registry", "list", "--registry", registry_url, "--json")
    rows = json.loads(out)
    assert [r["id"] for r in rows] == [1, 2, 3]
    assert rows[0]["estimates"]["gyro_drift_z"]["value"] == docs[0]["gyro_drift"]["value"][2]
    rc, out, err = run(capsys, "registry", "show", "2", "--registry", registry_url)
    assert rc == 0 and sessions[1] in out and "accel_bias_y" in out and "current" in out


def test_supersede_from_the_command_line_and_the_history_that_follows(registry_url, sessions, capsys):
    run(capsys, "calibrate", *sessions, "--store", "--registry", registry_url)
    rc, out, err = run(capsys, "registry", "supersede", "2", "--by", "3", "--reason",
                       "loose mounting", "--registry", registry_url, "--operator", "ana")
    assert rc == 0 and "superseded by 3" in out, err
    rc, out, err = run(capsys, "registry", "supersede", "2", "--by", "4", "--reason", "again",
                       "--registry", registry_url)
    assert rc == 2 and err.strip() == ("labkit registry supersede: error: supersede: calibration "
                                       "2 is already superseded by 3")
    rc, out, _ = run(capsys, "registry", "list", "--serial", SERIAL, "--registry", registry_url)
    assert [ln.split()[0] for ln in out.splitlines()[1:]] == ["1", "3", "4", "5", "6"]
    rc, out, _ = run(capsys, "registry", "list", "--history", "--registry", registry_url)
    assert "superseded by 3" in out
    rc, out, _ = run(capsys, "registry", "show", "2", "--registry", registry_url)
    assert "SUPERSEDED" in out and "loose mounting" in out


def test_history_recovers_the_injected_aging_within_its_uncertainty(registry_url, sessions,
                                                                    capsys, tmp_path):
    run(capsys, "calibrate", *sessions, "--store", "--registry", registry_url)
    rc, out, err = run(capsys, "history", SERIAL, "-o", tmp_path / "h", "--registry", registry_url,
                       "--limit", "gyro_drift=0.5", "--store")
    assert rc == 0, err
    doc = json.loads((tmp_path / "h" / "history.json").read_text())
    (series,) = doc["series"]
    assert series["key"] == "static / 20 Hz" and series["n"] == len(DAYS)
    ax = series["estimates"]["accel_bias_x"]["aging"]
    # b^ ~ N(b, se^2) when the sigmas are honest (validated by the filter's NEES): 3 se
    assert abs(ax["slope_per_year"] - AGING_MPS2_PER_YEAR) < 3 * ax["slope_se_per_year"]
    assert ax["slope_se_per_year"] < AGING_MPS2_PER_YEAR / 2       # the test can tell aging
    for name in ("accel_bias_y", "accel_bias_z", "gyro_drift_x"):   # no aging injected
        a = series["estimates"][name]["aging"]
        assert abs(a["slope_per_year"]) < 3 * a["slope_se_per_year"], name
    gz = series["estimates"]["gyro_drift_z"]
    assert gz["band"] == {"kind": "absolute", "limit": 0.5, "low": -0.5, "high": 0.5,
                          "source": "--limit gyro_drift"}
    assert gz["verdict"] == "pass"
    # without --limit: the unit's pass limits (the sessions' stations name none: the data
    # sheet's 12 mg), the report's rule; the thesis's 15 % is information
    ay = series["estimates"]["accel_bias_y"]
    assert ay["band"]["kind"] == "absolute" and ay["band"]["source"] == "data sheet"
    assert ay["band"]["limit"] == pytest.approx(12 * 9.80665e-3)
    assert ay["repeatability"]["pct_limit"] == 15.0 and ay["repeatability"]["pct"] == "information"
    assert ay["verdict"] == "pass"
    rows = list(csv.DictReader(open(tmp_path / "h" / "history.csv")))
    assert [r["session_path"] for r in rows] == [str(pathlib.Path(p).resolve()) for p in sessions]
    assert float(rows[2]["accel_bias_x"]) == series["estimates"]["accel_bias_x"]["points"][2]["value"]
    html = (tmp_path / "h" / "index.html").read_text()
    for f in ("trend_accel_bias", "trend_gyro_drift"):
        assert f"plots/{f}.png" in html and (tmp_path / "h" / "plots" / f"{f}.svg").exists()
    assert "registered as report 1" in out and "accel_bias_x" in out
    rc, out, _ = run(capsys, "registry", "show", "1", "--registry", registry_url)
    assert "in report 1" in out


def test_report_takes_its_group_from_the_registry_and_is_registered(registry_url, sessions,
                                                                    capsys, tmp_path):
    run(capsys, "calibrate", *sessions, "--store", "--registry", registry_url)
    rc, out, err = run(capsys, "report", "--serial", SERIAL, "--since", "2026-08-01",
                       "-o", tmp_path / "r", "--store", "--registry", registry_url)
    assert rc == 0, err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert [s["path"] for s in summary["sessions"]] == [
        str(pathlib.Path(p).resolve()) for p in sessions[4:]]
    assert "registered as report 1 (2 calibration(s)" in out
    rc, out, _ = run(capsys, "registry", "show", "5", "--registry", registry_url)
    assert "in report 1" in out


def test_report_of_a_failing_session_names_it_and_exits_non_zero(sessions, tmp_path, capsys):
    from test_calib_session import write_session as write_unsegmented

    bad = str(write_unsegmented(tmp_path / "bad", with_segment=False))   # nothing to calibrate
    rc, out, err = run(capsys, "report", sessions[0], bad, "-o", tmp_path / "r")
    assert rc == 2 and (tmp_path / "r" / "index.html").exists()
    assert err.count("labkit report: error:") == 1 and bad in err


@pytest.mark.parametrize("argv, what", [
    (["--registry", "mysql://u@h/db"], "runs on SQLite or PostgreSQL, not mysql"),
    (["--registry", "not a url"], "is not a registry URL"),
    (["--registry", "sqlite:////no/such/folder/r.sqlite"], "folder /no/such/folder does not exist"),
    (["--registry", "postgresql://labkit@127.0.0.1:1/x"], "cannot open the registry"),
    (["--registry", "postgresql://labkit:secret@127.0.0.1:1/x"], "labkit:***@127.0.0.1:1/x"),
])
def test_a_bad_registry_is_one_clear_line(argv, what, capsys):
    rc, out, err = run(capsys, "registry", "list", *argv)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and what in err, err
    assert "secret" not in err


def test_the_registry_comes_from_the_station_else_the_lab_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LABKIT_HOME", str(tmp_path / "home"))
    rc, out, _ = run(capsys, "registry", "init")
    assert rc == 0 and f"sqlite:///{tmp_path}/home/registry.sqlite" in out and "created" in out
    assert (tmp_path / "home" / "registry.sqlite").exists()
    station = tmp_path / "lab.yaml"
    station.write_text(f"base: builtin\nimu: {{port: sim}}\nregistry: sqlite:///{tmp_path}/lab.sqlite\n")
    rc, out, _ = run(capsys, "registry", "upgrade", "--station", station)
    assert rc == 0 and (tmp_path / "lab.sqlite").exists() and "created" in out
    rc, out, _ = run(capsys, "registry", "init", "--station", station)
    assert "already current" in out
    station.write_text("base: builtin\nregistry: sqlite:///x.sqlite\nregistry_typo: 1\n")
    rc, out, err = run(capsys, "registry", "list", "--station", station)
    assert rc == 2 and f"{station}:3: registry_typo" in err
    station.write_text("base: builtin\nimu: {port: sim}\nregistry: postgresql://u:pw@host/db\n")
    rc, out, err = run(capsys, "registry", "list", "--station", station)
    assert rc == 2 and f"{station}:3: registry: the URL holds a password" in err


def test_report_arguments_that_cannot_go_together(capsys, tmp_path):
    for argv, what in ((["-o", tmp_path], "give session files"),
                       (["x.h5", "--serial", "1", "-o", tmp_path], "not both"),
                       (["x.h5", "--since", "2026-01-01", "-o", tmp_path], "--since needs --serial")):
        rc, out, err = run(capsys, "report", *argv)
        assert rc == 2 and what in err, err


def test_history_page_renders_in_headless_chromium(sessions, tmp_path, capsys):
    from labkit.report.html import browser_check, find_chromium, screenshot

    if find_chromium() is None:
        pytest.skip("chromium is not installed (CI: apt-get update && apt-get install -y chromium)")
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    run(capsys, "calibrate", *sessions, "--store", "--registry", url)
    assert run(capsys, "history", SERIAL, "-o", tmp_path / "h", "--registry", url)[0] == 0
    got = browser_check(tmp_path / "h" / "index.html")
    assert sorted(pathlib.Path(im["src"]).name for im in got["images"]) == [
        "trend_accel_bias.png", "trend_gyro_drift.png"]
    assert all(im["complete"] and im["width"] > 0 for im in got["images"]), got["images"]
    assert got["simulated_banner"] is True
    shot = screenshot(tmp_path / "h" / "index.html", tmp_path / "history.png", height_px=1600)
    artifacts = os.environ.get("LABKIT_ARTIFACTS_DIR")      # CI keeps the screenshot
    if artifacts:
        pathlib.Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, pathlib.Path(artifacts) / "history-screenshot.png")
