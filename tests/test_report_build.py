"""`labkit report` end to end on small synthetic sessions: files, numbers, the page in Chromium."""
import csv
import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from labkit.core.errors import SessionError
from labkit.report import build
from labkit.report.html import browser_check, find_chromium, screenshot
from test_report_support import NOMINAL_ACCEL, NOMINAL_GYRO, calibration_of, write_session

CHROMIUM_APT = "apt-get update && apt-get install -y chromium"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Five sessions as the fixture set has them (three mountings at 133 Hz, one at 20 Hz, one at
    6 deg/s), mountings 2 and 3 with biases moved by known amounts; one report of them."""
    root = tmp_path_factory.mktemp("report")
    shift_a = np.array([[0, 0, 0], [0.04, -0.03, 0.05], [-0.05, 0.02, -0.03]])
    shift_g = np.array([[0, 0, 0], [0.02, -0.01, 0.03], [-0.03, 0.02, -0.01]])
    paths = [write_session(root / "sessions", mounting=f"M{i + 1}", seed=i, day=i,
                           accel_bias=NOMINAL_ACCEL * (1 + shift_a[i]),
                           gyro_drift=NOMINAL_GYRO * (1 + shift_g[i]))
             for i in range(3)]
    paths.append(write_session(root / "sessions", rate_hz=20.0, seed=3, day=3))
    paths.append(write_session(root / "sessions", rate_hz=20.0, seed=4, day=4, yaw_rate_dps=6.0))
    index = build.build_report(paths, root / "out",
                               options=build.ReportOptions(progress=False, workers=2))
    doc = json.loads((root / "out" / "summary.json").read_text())
    results = {p: calibration_of(p) for p in paths}   # what `labkit calibrate --json` prints
    return {"root": root, "paths": paths, "index": pathlib.Path(index), "results": results,
            "doc": doc}


def test_writes_the_page_tables_and_every_plot_twice(report):
    out = report["index"].parent
    assert report["index"] == out / "index.html"
    assert (out / "summary.csv").exists()
    page = report["index"].read_text()
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    svgs = sorted(p.name for p in (out / "plots").glob("*.svg"))
    assert [p[:-4] for p in pngs] == [s[:-4] for s in svgs]
    # 5 sessions x (convergence, temperature, Allan) + one repeatability + one rate comparison
    assert len(pngs) == 5 * 3 + 1 + 1
    for name in pngs:
        assert f'src="plots/{name}"' in page
        assert f'href="plots/{name[:-4]}.svg"' in page
    assert all((out / "plots" / s).read_text().lstrip().startswith(("<?xml", "<svg")) for s in svgs)


def test_numbers_equal_labkit_calibrate_json(report):
    doc = report["doc"]
    assert [s["path"] for s in doc["sessions"]] == report["paths"]
    for s in doc["sessions"]:
        expected = report["results"][s["path"]].to_json_dict(session_path=s["path"])
        assert s["calibration"] == expected
    with open(report["index"].parent / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5
    for row, s in zip(rows, doc["sessions"]):
        c = s["calibration"]
        for i, ax in enumerate("xyz"):
            assert float(row[f"accel_bias_{ax}_mps2"]) == c["accel_bias"]["value"][i]
            assert float(row[f"gyro_drift_sigma_{ax}_dps"]) == c["gyro_drift"]["sigma"][i]


def test_numbers_are_the_injected_biases_within_the_filter_s_sigma(report):
    """The numbers agreeing with `labkit calibrate` says the report shows what the calibration
    computed; this says the calibration is right: each session's estimate against the biases
    written into its record (the synthetic mounting is perfect: the noise sigma applies), 4
    sigma per component (6 components x 5 sessions: a false alarm 30 x 6e-5)."""
    for s in report["doc"]["sessions"]:
        truth = s["sim_truth"]
        for q, key in (("accel_bias", "accel_bias_mps2"), ("gyro_drift", "gyro_drift_dps")):
            c = s["calibration"][q]
            err = np.asarray(c["value"]) - np.asarray(truth[key])
            assert np.all(np.abs(err) < 4 * np.asarray(c["sigma_noise"])), (s["file"], q, err)


def test_numbers_equal_the_cli_output(report):
    path = report["paths"][0]
    run = subprocess.run([sys.executable, "-m", "labkit", "calibrate", "--json", path],
                         capture_output=True, text=True, timeout=120, check=True)
    printed = json.loads(run.stdout.strip().splitlines()[-1])
    assert report["doc"]["sessions"][0]["calibration"] == printed


def test_groups_and_the_report_statistics_come_from_the_shown_numbers(report):
    doc = report["doc"]
    keys = [(g["key"]["imu_serial"], g["key"]["test_type"], g["key"]["rate_hz"]) for g in doc["groups"]]
    assert keys == sorted(keys) and len(keys) == 3
    (g133,) = [g for g in doc["groups"] if g["key"]["rate_hz"] == 133.0]
    assert g133["key"]["test_type"] == "static"
    values = np.array([s["calibration"]["gyro_drift"]["value"] for s in doc["sessions"][:3]])
    rep = g133["repeatability"]["gyro_drift"]
    assert np.allclose(rep["mean"], values.mean(axis=0))
    assert np.allclose(rep["std"], values.std(axis=0, ddof=1))
    dev = 100 * np.abs(values - values.mean(axis=0)).max(axis=0) / np.abs(values.mean(axis=0))
    assert np.allclose(rep["max_deviation_pct"], dev)
    (g_rate,) = [g for g in doc["groups"] if g["key"]["test_type"] == "yaw 6 deg/s"]
    assert g_rate["repeatability"]["accel_bias"]["pass"] is None          # one mounting
    (cmp,) = doc["rate_comparison"]
    assert [r["rate_hz"] for r in cmp["rows"]] == [20.0, 133.0]
    v = g133["variance"]["accel_bias"]
    assert not v["turn_on_separable"] and v["axes"][0]["in_run"]["std"] > 0


def test_data_quality_and_simulated_flag(report):
    doc = report["doc"]
    assert doc["any_simulated"] is True
    for s in doc["sessions"]:
        q = s["quality"]
        assert q["good_packets"] == q["n_samples"] and q["bad_packets"] == 0 and q["ok"]
        assert q["actual_rate_hz"] == pytest.approx(s["nominal_rate_hz"], rel=1e-9)
        assert q["dt_jitter_ms"] < 1e-6 and q["host_latency_mean_ms"] == pytest.approx(0.0, abs=1e-9)
        assert s["simulated"] is True and s["sim_truth"]["accel_bias_mps2"]
    page = report["index"].read_text()
    assert 'id="simulated-banner"' in page and page.count(">SIMULATED<") == 2 * 5


def test_allan_terms_in_the_json(report):
    s = report["doc"]["sessions"][0]
    gx = s["allan"]["gyro"][0]
    assert gx["sensor"] == "gyro" and gx["unit"] == "deg/s" and 1.0 in gx["tau_s"]
    arw = gx["coefficients"]["angle_random_walk_deg_rthr"]
    assert arw == pytest.approx(4.5, rel=0.3)     # synth white noise at the data-sheet 4.5 deg/sqrt(h)
    vrw = s["allan"]["accel"][2]["coefficients"]["velocity_random_walk_mps_rthr"]
    assert vrw == pytest.approx(1.0, rel=0.3)


def test_renders_in_headless_chromium(report, tmp_path_factory):
    if find_chromium() is None:
        pytest.skip(f"chromium is not installed (CI: {CHROMIUM_APT})")
    got = browser_check(report["index"])
    assert got["summary_rows"] == 5
    assert got["simulated_banner"] is True
    on_disk = sorted(p.name for p in (report["index"].parent / "plots").glob("*.png"))
    shown = sorted(pathlib.Path(im["src"]).name for im in got["images"])
    assert shown == on_disk                                   # every plot is on the page
    broken = [im["src"] for im in got["images"] if not (im["complete"] and im["width"] > 0)]
    assert broken == []
    shot = tmp_path_factory.mktemp("artifacts") / "screenshot.png"
    screenshot(report["index"], shot)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    artifacts = os.environ.get("LABKIT_ARTIFACTS_DIR")      # CI keeps the screenshot
    if artifacts:
        pathlib.Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, pathlib.Path(artifacts) / "report-screenshot.png")


def test_a_broken_image_is_caught(report, tmp_path):
    if find_chromium() is None:
        pytest.skip(f"chromium is not installed (CI: {CHROMIUM_APT})")
    copy = tmp_path / "copy"
    shutil.copytree(report["index"].parent, copy)
    victim = sorted((copy / "plots").glob("*.png"))[0]
    victim.write_bytes(b"not a png")
    got = browser_check(copy / "index.html")
    broken = [im["src"] for im in got["images"] if not im["width"]]
    assert broken == [f"plots/{victim.name}"]


def test_folder_argument_and_missing_files(report, tmp_path):
    folder = report["root"] / "sessions"
    assert build.resolve_sessions([str(folder)]) == sorted(str(p) for p in folder.glob("*.h5"))
    assert build.resolve_sessions(report["paths"][:1] * 2) == report["paths"][:1]
    with pytest.raises(SessionError, match="no such session file"):
        build.resolve_sessions([str(tmp_path / "nope.h5")])
    with pytest.raises(SessionError, match="holds no session files"):
        build.resolve_sessions([str(tmp_path)])


def test_the_report_reads_its_sessions_and_never_writes_them(tmp_path, monkeypatch):
    import labkit.calib.run as run
    from labkit.flows.calibrate import calibrate_session

    calls = []
    real = run.calibrate_loaded
    monkeypatch.setattr(run, "calibrate_loaded",
                        lambda s, *a, **k: calls.append(str(s.path)) or real(s, *a, **k))
    paths = [write_session(tmp_path / "s", duration_s=8.0, seed=9, mounting="A", simulated=False)]
    before = pathlib.Path(paths[0]).read_bytes()
    opts = build.ReportOptions(progress=False, workers=1)
    build.build_report(paths, tmp_path / "r1", options=opts)
    doc1 = json.loads((tmp_path / "r1" / "summary.json").read_text())
    assert calls == paths and pathlib.Path(paths[0]).read_bytes() == before
    calibrate_session(paths[0], store=True)     # `labkit calibrate --store`
    n = len(calls)
    build.build_report(paths, tmp_path / "r2", options=opts)
    doc2 = json.loads((tmp_path / "r2" / "summary.json").read_text())
    assert len(calls) == n                     # the second report read the stored result
    assert doc1["sessions"][0]["calibration"] == doc2["sessions"][0]["calibration"]
    assert doc2["sessions"][0]["integration"] == doc1["sessions"][0]["integration"]
    assert [c["case"] for c in doc1["sessions"][0]["integration"]] == [1, 2, 3, 4]
    page = (tmp_path / "r2" / "index.html").read_text()
    assert 'id="simulated-banner"' not in page and ">hardware<" in page


def test_an_aborted_run_is_listed_apart_not_pooled(tmp_path):
    """Three complete mountings and a Ctrl-C run of M1 (14 s of 60 s) whose biases sit far off:
    pooled, it would move M1's mean and the verdicts; by default it is calibrated, shown and
    left out, with its reason; --include-incomplete pools it and says so."""
    root = tmp_path / "sessions"
    paths = [write_session(root, mounting=f"M{i + 1}", seed=20 + i, day=i, duration_s=20.0,
                           planned_s=20.0) for i in range(3)]
    far = NOMINAL_ACCEL + np.array([0.0, 0.0, 0.02])
    paths.append(write_session(root, mounting="M1", seed=30, day=5, duration_s=14.0,
                               planned_s=60.0, status="interrupted", accel_bias=far))
    opts = dict(progress=False, workers=1, integration=False)
    build.build_report(paths, tmp_path / "r", options=build.ReportOptions(**opts))
    doc = json.loads((tmp_path / "r" / "summary.json").read_text())
    (g,) = doc["groups"]
    aborted = doc["sessions"][3]
    assert aborted["id"] not in g["sessions"] and len(g["sessions"]) == 3
    assert aborted["calibration"] is not None and aborted["repeatability"] == "excluded"
    (x,) = doc["excluded"]
    assert x["session"] == aborted["id"]
    assert x["reason"].startswith("run interrupted (operator stop); 14 s recorded of the 60 s")
    assert any(n.startswith("incomplete record") for n in aborted["calibration"]["notes"])
    page = (tmp_path / "r" / "index.html").read_text()
    assert 'id="excluded-table"' in page and x["reason"] in page
    m1 = g["repeatability"]["accel_bias"]["mountings"][0]
    assert m1["sessions"] == [doc["sessions"][0]["id"]]
    # on request it is pooled into M1, and the page says it was
    build.build_report(paths, tmp_path / "r2",
                       options=build.ReportOptions(include_incomplete=True, **opts))
    doc2 = json.loads((tmp_path / "r2" / "summary.json").read_text())
    (g2,) = doc2["groups"]
    assert len(g2["sessions"]) == 4 and doc2["excluded"] == []
    assert len(g2["repeatability"]["accel_bias"]["mountings"][0]["sessions"]) == 2
    assert "Pooled although incomplete" in (tmp_path / "r2" / "index.html").read_text()
    # a lower completeness fraction accepts the 23 % record, not the interruption
    build.build_report(paths, tmp_path / "r3",
                       options=build.ReportOptions(min_record_fraction=0.2, **opts))
    doc3 = json.loads((tmp_path / "r3" / "summary.json").read_text())
    assert [x["reason"] for x in doc3["excluded"]] == ["run interrupted (operator stop)"]


def test_calibrate_warns_on_an_incomplete_record_and_warm_starts(tmp_path):
    short = write_session(tmp_path / "s", duration_s=10.0, planned_s=60.0, seed=41,
                          status="interrupted")
    r = subprocess.run([sys.executable, "-m", "labkit", "calibrate", short], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "warning:" in r.stderr and "incomplete record: run interrupted" in r.stderr
    assert "note: incomplete record" in r.stdout
    r = subprocess.run([sys.executable, "-m", "labkit", "calibrate", "--json", "--tilt-sigma",
                        "0", "--heading-sigma", "0", short], capture_output=True, text=True,
                       timeout=120, check=True)
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    assert doc["accel_bias"]["sigma_mounting"] == [0.0, 0.0, 0.0]
    assert doc["mounting"]["source"] == "command line"
    assert doc["record"]["complete"] is False
    full = write_session(tmp_path / "s", duration_s=20.0, seed=42, day=1)
    cold = tmp_path / "cold.json"
    r = subprocess.run([sys.executable, "-m", "labkit", "calibrate", "--json", full],
                       capture_output=True, text=True, timeout=120, check=True)
    cold.write_text(r.stdout.strip())
    r = subprocess.run([sys.executable, "-m", "labkit", "calibrate", "--warm-start", str(cold),
                        "--store", full], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"warm start from {cold}" in r.stdout
    from labkit.calib.run import stored_result
    from labkit.session.store import SessionStore
    s = SessionStore.open(full)
    warm, zero = stored_result(s, warm=True), stored_result(s)
    assert warm is not None and warm.warm_start["source"] == str(cold)
    assert zero is None            # the warm start is stored apart; the calibration is not it
    build.build_report([full], tmp_path / "r", options=build.ReportOptions(
        progress=False, workers=1, integration=False))
    doc = json.loads((tmp_path / "r" / "summary.json").read_text())
    ws = doc["sessions"][0]["warm_start"]
    assert ws["source"] == str(cold) and ws["convergence_time_s"] == warm.convergence_time_s
    assert (tmp_path / "r" / "plots" / "01_" f"{pathlib.Path(full).stem}_warm_start.png").exists()
