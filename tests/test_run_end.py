"""The end of `labkit run`, in order and at once: the status and the table's read-back the
moment the safe stop is confirmed, then "calibrating <session> ..." and the result with its
verdict against the station's pass limits, the session path last; the same end as JSON."""
import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import ROOT, run_labkit
from labkit.core.station import PassLimits
from labkit.core.status import EXIT_CALIBRATION_FAILED
from labkit.procedure.options import RunResult
from labkit.session.store import SessionStore
from labkit.ui.end import EndSummary, end_lines, pass_verdict

STAMP = re.compile(r"\d\d:\d\d:\d\d \[wall +\d+\.\d s, run +(?P<run>\d+\.\d) s\] (?P<text>.*)$")
MG, DEG_H = 9.80665e-3, 1 / 3600.0        # 1 mg in m/s^2, 1 deg/h in deg/s


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One short static run, calibrated at its end, its summary as JSON: the text end on
    stderr after the log, the JSON alone on stdout."""
    tmp = tmp_path_factory.mktemp("end")
    r = run_labkit("run", ROOT / "tests" / "procedures" / "static_short.yaml", "--out", tmp,
                   "--seed", 5, "--json", cwd=tmp)
    return SimpleNamespace(proc=r, err=r.stderr.splitlines(), doc=json.loads(r.stdout))


def test_table_safe_is_said_within_a_second_of_run_time_before_any_calibration(calibrated):
    err = calibrated.err
    stamped = [(k, float(m["run"]), m["text"]) for k, ln in enumerate(err)
               if (m := STAMP.match(ln))]
    last_end = [(k, t) for k, t, text in stamped if re.match(r" +step 6/6 \w+ ended", text)]
    safe = [(k, t) for k, t, text in stamped if text.startswith("table safe: ")]
    assert len(last_end) == 1 and len(safe) == 1, err
    assert 0.0 <= safe[0][1] - last_end[0][1] <= 1.0
    head = err.index("table safe: all axes off, interlocks open (read back)")
    calibrating = [k for k, ln in enumerate(err) if ln.startswith("calibrating ")]
    assert len(calibrating) == 1 and safe[0][0] < head < calibrating[0], err
    assert err[head - 1] == "status: completed (all steps done)"
    assert err[head + 1].startswith("data quality: ")
    name = Path(calibrated.doc["session"]).name
    assert err[calibrating[0]] == f"calibrating {name} ..."
    table = next(k for k, ln in enumerate(err) if ln.startswith("labkit calibration: "))
    verdict = next(k for k, ln in enumerate(err) if ln.startswith("verdict: "))
    assert calibrating[0] < table < verdict < len(err) - 1
    assert err[-1] == calibrated.doc["session"] and err[-1].endswith(".h5")


def test_the_session_s_own_times_say_the_same(calibrated):
    s = SessionStore.open(calibrated.doc["session"])
    record_end = max(g.t_end_s for g in s.segments)
    safe = [e.t_s for e in s.events if e.message.startswith("table safe: ")]
    assert len(safe) == 1 and 0.0 <= safe[0] - record_end <= 1.0


def test_the_json_end_is_the_text_end(calibrated):
    d, err = calibrated.doc, calibrated.err
    assert calibrated.proc.returncode == d["exit_status"] == 0, calibrated.proc.stderr
    assert calibrated.proc.stdout.count("\n") == 1          # one document, nothing else
    assert (d["status"], d["reason"]) == ("completed", "all steps done")
    assert d["table"]["state"] == "safe"
    assert f"table safe: {d['table']['read_back']} (read back)" in err
    assert d["data_quality"]["samples"] > 0 and d["data_quality"]["bad_packets"] == 0
    assert d["mounting"] == {"id": "M1", "source": "default"}
    cal = d["calibration"]
    assert cal["error"] is None and cal["result"]["session"] == d["session"]
    verdict_line = next(ln for ln in err if ln.startswith("verdict: "))
    assert verdict_line.startswith(f"verdict: {cal['verdict']['verdict'].replace('fail', 'FAIL')}")


def test_the_verdict_is_each_estimate_against_the_pass_limit_with_two_sigma(calibrated):
    """Recomputed here from the JSON's own numbers: |x| + 2 sigma within the limit passes,
    |x| - 2 sigma beyond it fails (the station's limits: the built-in one names none, so the
    data sheet's 12 mg and 3600 deg/h)."""
    cal = calibrated.doc["calibration"]
    v = cal["verdict"]
    assert v["limits"] == {"accel_bias_mg": 12.0, "gyro_drift_deg_h": 3600.0}
    for q, unit in (("accel_bias", MG), ("gyro_drift", DEG_H)):
        limit = v["limits"]["accel_bias_mg" if q == "accel_bias" else "gyro_drift_deg_h"]
        x = np.abs(np.asarray(cal["result"][q]["value"])) / unit
        u = np.asarray(cal["result"][q]["sigma"]) / unit
        want = ["pass" if a + 2 * b <= limit else "fail" if a - 2 * b > limit else "inconclusive"
                for a, b in zip(x, u)]
        assert v["axes"][q] == want
    # the simulated unit is well inside its data sheet: anything else is a wrong verdict
    assert v["verdict"] == "pass" and v["pass"] is True


# ------------------------------------------------------------------------- in process

def _calib(accel_mg, accel_sigma_mg, gyro_deg_h, gyro_sigma_deg_h):
    return SimpleNamespace(accel_bias_mps2=np.asarray(accel_mg) * MG,
                           accel_bias_sigma_mps2=np.asarray(accel_sigma_mg) * MG,
                           gyro_drift_dps=np.asarray(gyro_deg_h) * DEG_H,
                           gyro_drift_sigma_dps=np.asarray(gyro_sigma_deg_h) * DEG_H)


def test_a_bias_beyond_its_limit_fails_and_one_within_two_sigma_of_it_is_inconclusive():
    limits = PassLimits(accel_bias_mg=10.0, gyro_drift_deg_h=100.0)
    v = pass_verdict(_calib([1, -2, 3], [0.5] * 3, [10, 20, 30], [5] * 3), limits, "lab")
    assert v.verdict == "pass" and v.not_passed == []
    v = pass_verdict(_calib([1, -9.5, 3], [0.5] * 3, [10, 20, 30], [5] * 3), limits, "lab")
    assert v.verdict == "inconclusive" and v.axes["accel_bias"] == ["pass", "inconclusive", "pass"]
    v = pass_verdict(_calib([1, -9.5, 3], [0.5] * 3, [10, 20, -130], [5] * 3), limits, "lab")
    assert v.verdict == "fail" and v.axes["gyro_drift"] == ["pass", "pass", "fail"]
    text, style = v.line()
    assert text.startswith("verdict: FAIL: accel bias y -9.5 +- 0.5 mg within 2 sigma of 10 mg; "
                           "gyro drift z -130 +- 5 deg/h beyond 100 deg/h") and style == "bold red"


def test_a_failed_calibration_is_an_error_line_and_its_own_exit_status(tmp_path):
    res = RunResult(tmp_path / "s.h5", "completed", "all steps done", True, table_safe=True,
                    table_state="all axes off, interlocks open",
                    calibration_error="cannot store result 'fullmodel_x': too large")
    assert res.exit_code == EXIT_CALIBRATION_FAILED != 0
    lines = end_lines(res)
    bad = [(t, s) for t, s in lines if t.startswith("calibration failed: ")]
    assert bad == [("calibration failed: cannot store result 'fullmodel_x': too large; exit "
                    f"status {EXIT_CALIBRATION_FAILED} (the session is kept; `labkit calibrate` "
                    "on it tries again)", "bold red")]
    assert lines[-1][0] == str(tmp_path / "s.h5")
    assert EndSummary.of(res).to_json_dict()["calibration"]["error"].startswith("cannot store")
    # an interrupted run is not calibrated: its status says so, whatever else
    res.status = "interrupted"
    assert res.exit_code == 1
