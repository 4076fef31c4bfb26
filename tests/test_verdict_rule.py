"""One verdict rule for the report, `labkit history` and the end of a run: absolute limits decide,
the thesis's percentage of the mean informs; aging only over a span that supports it.

Bounds come from the data sheet (thesis table 2.1): accelerometer bias 12 mg, gyro bias 1 deg/s
= 3600 deg/h, with 1 mg = 9.80665e-3 m/s^2 (standard gravity), and a guard band of 2 sigma."""
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from labkit.core.station import PassLimits
from labkit.registry.history import HistoryOptions, format_history, history_doc
from labkit.registry.queries import Entry
from labkit.report.stats import Estimate, RepeatabilityLimits, repeatability
from labkit.report.verdicts import judge_result

MG = 9.80665e-3                         # m/s^2
T0 = datetime(2026, 3, 2, 9, 0, tzinfo=timezone.utc)


def result(accel_mg, gyro_deg_h, accel_sigma_mg=0.05, gyro_sigma_deg_h=5.0) -> dict:
    """A result as `labkit calibrate --json` prints it (m/s^2, deg/s)."""
    return {"accel_bias": {"value": [a * MG for a in accel_mg], "sigma": [accel_sigma_mg * MG] * 3,
                           "unit": "m/s^2"},
            "gyro_drift": {"value": [g / 3600 for g in gyro_deg_h],
                           "sigma": [gyro_sigma_deg_h / 3600] * 3, "unit": "deg/s"}}


@pytest.mark.parametrize("accel_mg, gyro_deg_h, verdict, named", [
    ((1.3, -5.6, 11.0), (600.0, -500.0, 1260.0), "pass", None),
    ((1.3, -5.6, 12.5), (600.0, -500.0, 1260.0), "fail", "accel_bias_z"),        # 12.5 - 0.1 > 12
    ((1.3, -5.6, 11.95), (600.0, -500.0, 1260.0), "inconclusive", "accel_bias_z"),
    ((1.3, -5.6, 1.0), (600.0, -3700.0, 1260.0), "fail", "gyro_drift_y"),
])
def test_one_calibration_is_judged_against_its_bounds(accel_mg, gyro_deg_h, verdict, named):
    v = judge_result(result(accel_mg, gyro_deg_h), PassLimits(), "data sheet")
    assert v.verdict == verdict
    assert len(v.estimates) == 6 and [e.unit for e in v.estimates] == ["mg"] * 3 + ["deg/h"] * 3
    text = v.summary()
    assert text.startswith(f"{verdict}: ")
    if named is None:
        assert "accel bias 12 mg, gyro drift 3600 deg/h; data sheet" in text
    else:
        assert named in text and [e.name for e in v.estimates if e.verdict != "pass"] == [named]
    # the station's own limits for the unit decide where given
    tight = judge_result(result(accel_mg, gyro_deg_h), PassLimits(accel_bias_mg=1.0))
    assert tight.verdict == "fail" and "accel_bias_x" in tight.summary()


def _entry(i, t, values: dict) -> Entry:
    est = {n: {"quantity": n.rsplit("_", 1)[0], "axis": n[-1], "value": v, "sigma": s,
               "unit": "m/s^2" if n.startswith("accel") else "deg/s"}
           for n, (v, s) in values.items()}
    return Entry(id=i, recorded_utc=t, unit_serial=7, unit_model="IMU400CD-200",
                 mounting_id=f"M{i}", operator="ana", procedure_name="static_133hz",
                 procedure_sha256="0" * 64, session_path=f"/nowhere/{i}.h5",
                 session_sha256="0" * 64, session_run_id=f"run{i}", session_start_utc=t,
                 session_status="completed", session_labkit_version="x", software_version="x",
                 test_type="static", nominal_rate_hz=133.0, simulated=False, simulated_by=None,
                 n_states=15, n_samples=1000, duration_s=600.0, convergence_time_s=10.0,
                 filter_config={}, estimates=est)


# Gyro z at 0.35 deg/s, one turn-on 25 % high: |mean| is far clear of its spread, the thesis's
# 10 % reads "beyond", yet every value and the deviation (0.06 deg/s = 210 deg/h) are well
# inside the data sheet's 1 deg/s.
GYRO_Z = [0.35, 0.35, 0.4375]


def test_history_and_report_give_one_verdict_where_the_percentage_alone_would_fail():
    sigma = 1e-3
    ests = [Estimate(session=f"s{i}", imu_serial=7, mounting_id=f"M{i}", test_type="static",
                     rate_hz=133.0, accel_bias=np.array([0.01, 0.02, 0.03]),
                     accel_bias_sigma=np.full(3, 1e-4), gyro_drift=np.array([0.17, 0.14, z]),
                     gyro_drift_sigma=np.full(3, sigma)) for i, z in enumerate(GYRO_Z)]
    rep = repeatability(ests, "gyro_drift", RepeatabilityLimits())
    assert rep["pct_meaningful"][2] and rep["pct_reading"][2] == "fail"
    assert rep["axis_percent"][2] == "information" and rep["verdict"] == "pass"
    entries = [_entry(i, T0 + timedelta(days=30 * i),
                      {"gyro_drift_z": (z, sigma), "accel_bias_x": (0.01, 1e-4)})
               for i, z in enumerate(GYRO_Z)]
    doc = history_doc(entries, 7, HistoryOptions())
    gz = doc["series"][0]["estimates"]["gyro_drift_z"]
    assert gz["verdict"] == rep["verdict"] == "pass"
    assert gz["repeatability"]["pct_reading"] == "fail" and gz["repeatability"]["pct"] == "information"
    assert gz["band"]["limit"] == pytest.approx(1.0) and gz["band"]["source"] == "data sheet"
    assert [p["verdict"] for p in gz["points"]] == ["pass"] * 3
    # an estimate outside its bound fails in both
    entries[2].estimates["gyro_drift_z"]["value"] = 1.1
    assert history_doc(entries, 7, HistoryOptions())["series"][0]["estimates"][
        "gyro_drift_z"]["verdict"] == "fail"


@pytest.mark.parametrize("n, step, reported", [
    (3, timedelta(minutes=1), False),          # the two-minute span
    (2, timedelta(days=30), False),            # two points always fit a line
    (3, timedelta(days=3), False),             # six days
    (3, timedelta(days=4), True),              # eight days, three calibrations
])
def test_aging_is_reported_only_over_a_span_that_supports_it(n, step, reported):
    entries = [_entry(i, T0 + i * step, {"gyro_drift_y": (0.14 + 0.01 * (-1) ** i, 1e-3)})
               for i in range(n)]
    doc = history_doc(entries, 7, HistoryOptions())
    a = doc["series"][0]["estimates"]["gyro_drift_y"]["aging"]
    line = next(ln for ln in format_history(doc).splitlines() if "gyro_drift_y" in ln)
    if reported:
        assert a["slope_per_year"] is not None and "deg/s" in line
    else:
        assert a["slope_per_year"] is None and a["note"].startswith("not enough span")
        assert "not enough span" in line and "e+" not in line
    assert "Aging from 3 calibrations over 7 days" in format_history(doc)
