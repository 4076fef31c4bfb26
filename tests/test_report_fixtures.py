"""The report of the fixture sessions against the simulator's truth recorded in them.

Three mountings at 133 Hz are three power-ups of the simulated unit, each with its own turn-on
biases (meta sim_truth); a fourth run of M1 lost its IMU link half-way and must stay out. What
the unit adds on top of them under gravity (scale factor, misalignment, non-linearity) is the
same for every mounting, so the spread across mountings and each mounting's deviation from the
mean must match the injected ones, within the
estimation noise (the filter's 1-sigma) and the in-run wander of the simulated bias over one
record (a first-order Markov process).

The sessions also hold the calibrations stored when they were made; the report here ignores
them (reuse_stored=False) and calibrates every record with the code under test, so that what is
compared with the simulator's truth is this code's estimate, never an earlier version's.
"""
import json
import math
import pathlib
import shutil

import numpy as np
import pytest

from labkit.report import build
from labkit.sim.imu_errors import ImuErrorModel

FIXTURES = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "sessions"


def _markov_mean_sd(sigma, tau_s, t_s):
    """1-sigma of the mean over t_s of a stationary first-order Markov process."""
    r = tau_s / t_s
    return sigma * math.sqrt(2 * r * (1 - r * (1 - math.exp(-1 / r))))


@pytest.fixture(scope="module")
def fixture_report(tmp_path_factory):
    files = sorted(FIXTURES.glob("*.h5"))
    # The repository carries them: a missing one is a failure, not a reason to test nothing.
    assert len(files) == 6, (f"{FIXTURES}: {len(files)} fixture sessions, 6 expected; make them "
                             "with python fixtures/make_fixtures.py")
    work = tmp_path_factory.mktemp("fixtures")
    copies = []
    for f in files:                      # the report may add results: never to the repo's files
        shutil.copy(f, work / f.name)
        copies.append(str(work / f.name))
    index = build.build_report(copies, work / "report",
                               options=build.ReportOptions(progress=False, workers=2,
                                                           reuse_stored=False))
    return json.loads((pathlib.Path(index).parent / "summary.json").read_text())


def test_the_six_fixture_sessions_are_the_promised_set(fixture_report):
    s = fixture_report["sessions"]
    kinds = sorted((x["test_type"], x["nominal_rate_hz"], x["status"]) for x in s)
    assert kinds == [("static", 20.0, "completed"), ("static", 133.0, "aborted"),
                     ("static", 133.0, "completed"), ("static", 133.0, "completed"),
                     ("static", 133.0, "completed"), ("yaw 6 deg/s", 20.0, "completed")]
    assert all(x["simulated"] and x["sim_truth"] for x in s)
    assert len({x["imu_serial"] for x in s}) == 1
    assert sum(p.stat().st_size for p in FIXTURES.glob("*.h5")) < 20 * 1024 * 1024


def test_the_aborted_run_is_listed_apart(fixture_report):
    (aborted,) = [x for x in fixture_report["sessions"] if x["status"] == "aborted"]
    (x,) = fixture_report["excluded"]
    assert x["file"] == aborted["file"] == "m1_static_133hz_aborted.h5"
    assert x["reason"].startswith("run aborted (IMU link lost")
    assert aborted["repeatability"] == "excluded" and aborted["record"]["fraction"] < 0.5
    (g,) = [g for g in fixture_report["groups"] if g["key"]["rate_hz"] == 133.0]
    assert aborted["id"] not in g["sessions"]


def test_no_verdict_comes_from_a_percentage_of_the_mean(fixture_report):
    """Accelerometer x: the mean (-0.008 m/s^2) is within the tilt's g x 0.05 deg of zero, so
    its 40 % deviation has no reading at all; no percentage decides anywhere, and nothing in the
    example fails."""
    (g,) = [g for g in fixture_report["groups"] if g["key"]["rate_hz"] == 133.0]
    for rep in g["repeatability"].values():
        for i in range(3):
            spread = max(rep["std"][i], rep["spread"][i]["predicted"] or 0.0)
            assert rep["pct_meaningful"][i] == (abs(rep["mean"][i]) >= 3 * spread)
            assert rep["axis_percent"][i] == "information"
            assert (rep["pct_reading"][i] is None) == (not rep["pct_meaningful"][i])
    ra = g["repeatability"]["accel_bias"]
    assert ra["max_deviation_pct"][0] > 15.0 and ra["axis_percent"][0] == "information"
    assert all(v != "fail" for grp in fixture_report["groups"]
               for rep in grp["repeatability"].values() for v in rep["axis_verdict"])


def test_warm_starts_settle_sooner_than_the_zero_starts(fixture_report):
    warm = [x for x in fixture_report["sessions"] if x["warm_start"]]
    assert sorted(x["file"] for x in warm) == ["m1_static_133hz.h5", "m3_yaw_6dps_20hz.h5"]
    for x in warm:
        w = x["warm_start"]
        assert w["same_record"] and w["convergence_time_s"] is not None
        assert w["convergence_time_s"] < w["zero_start_convergence_time_s"]
        assert "warm_start" in x["plots"]


def test_spread_across_mountings_matches_the_injected_biases(fixture_report):
    (g,) = [g for g in fixture_report["groups"] if g["key"]["rate_hz"] == 133.0]
    by_id = {s["id"]: s for s in fixture_report["sessions"]}
    sessions = [by_id[i] for i in g["sessions"]]
    assert len(sessions) == 3
    model = ImuErrorModel()
    for q, truth_key, markov_sd in (("accel_bias", "accel_bias_mps2", model.bias_instability_accel_mps2),
                                    ("gyro_drift", "gyro_drift_dps", model.bias_instability_gyro_dps)):
        assert all(s["calibration"] is not None for s in sessions), [s["calibration_error"] for s in sessions]
        truth = np.array([s["sim_truth"][truth_key] for s in sessions])
        # the simulated mounting is perfect: the filter's own sigma, not the mounting term
        sigma = np.array([s["calibration"][q]["sigma_noise"] for s in sessions])
        record_s = np.mean([s["calibration"]["duration_s"] for s in sessions])
        # per estimate: its own 1-sigma and the Markov wander of the bias over the record
        noise = np.sqrt((sigma ** 2).mean(axis=0) +
                        _markov_mean_sd(markov_sd, model.bias_corr_time_s, record_s) ** 2)
        rep = g["repeatability"][q]
        dev_t = np.abs(truth - truth.mean(axis=0))
        assert np.all(np.abs(np.asarray(rep["std"]) - truth.std(axis=0, ddof=1)) <= 3 * noise), \
            (q, rep["std"], truth.std(axis=0, ddof=1), noise)
        assert np.all(np.abs(np.asarray(rep["max_deviation"]) - dev_t.max(axis=0))
                      <= 4 * noise * math.sqrt(2 / 3)), (q, rep["max_deviation"], dev_t.max(axis=0))
        # each mounting's deviation from the mean, signed
        got = np.array([m["deviation"] for m in rep["mountings"]])
        assert np.all(np.abs(got - (truth - truth.mean(axis=0))) <= 4 * noise * math.sqrt(2 / 3))
