"""A 48-record rate transfer (the shipped design with 4 s records) through `labkit run` and
`labkit calibrate` on a simulated unit whose counter wraps every 3 samples and whose bytes reach
the host in bursts of 5-15 samples, 10-80 ms late: the bench on which a counter unwrapped from
one step per read put the next motion into the records. One seed here; the shipped
rate_transfer over five seeds is validation/timing_full_model.py. The session's records then
contaminated on purpose, and what `calibrate --json` says of its assumptions.
"""
from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from labkit.calib.full_run import sim_truth_params
from labkit.session.store import SessionStore
from labkit.testing import badly_timed_station
from tests.conftest import ROOT, run_labkit, session_of

pytestmark = pytest.mark.slow

PROCEDURE = ROOT / "tests" / "procedures" / "rate_transfer_short.yaml"

STATION = badly_timed_station(wrap_samples=3, samples=(5, 15), latency_s=(0.010, 0.080))
# For one seed, 39 estimated parameters: with right sigmas each z is N(0, 1), so |z| > 4 has
# probability 2.5e-3 among all 39, and the sample std of 39 z-scores has sd 1/sqrt(78) = 0.11:
# 0.65 to 1.4 is more than 3 sd either way. A timing error of a record's worth (the defect:
# 6-7 sigma on the gyro scale factors) fails both.
Z_MAX_ONE_SEED, STD_BAND_ONE_SEED = 4.0, (0.65, 1.4)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    base = tmp_path_factory.mktemp("timing")
    station = base / "station.yaml"
    station.write_text(STATION)
    run = run_labkit("run", PROCEDURE, "--station", station, "--out", base / "sessions",
                     "--seed", 4, "--no-calibrate", "--quiet", timeout=280)
    assert run.returncode == 0, run.stdout + run.stderr
    path = session_of(run)
    cal = run_labkit("calibrate", path, "--json", "--store")
    assert cal.returncode == 0, cal.stderr
    return {"base": base, "path": path, "doc": json.loads(cal.stdout), "station": station}


def test_the_counter_is_unwrapped_without_one_invented_wrap(lab):
    s = SessionStore.open(lab["path"])
    assert s.imu.time_basis == "counter clock model"
    assert set(np.unique(np.diff(s.imu.counter_ext))) <= {21845, 21846}
    assert s.clock_model["unwrap"]["ambiguous_reads"] > 0.9 * s.clock_model["unwrap"]["reads"]


def test_every_parameter_within_its_sigma_of_the_truth(lab):
    s = SessionStore.open(lab["path"])
    doc = lab["doc"]["full_model"]
    assert doc["refused_records"] == []
    from labkit.calib.full_run import model_from_doc
    m = model_from_doc(doc["batch"])
    truth = sim_truth_params(s)
    idx = m.estimated
    z = (m.params[idx] - truth[idx]) / m.sigmas()[idx]
    assert idx.size == 39
    assert np.abs(z).max() <= Z_MAX_ONE_SEED, z
    assert STD_BAND_ONE_SEED[0] <= z.std() <= STD_BAND_ONE_SEED[1], z.std()


def test_the_result_of_48_records_is_stored_and_read_back(lab):
    """Larger than an HDF5 attribute holds: stored as a dataset, read back as written, and a
    second calibrate reuses it."""
    s = SessionStore.open(lab["path"])
    found = [r for r in s.results if r.name.startswith("fullmodel_")]
    assert len(found) == 1 and not s.result_problems
    stored = found[0].attrs["full_model"]
    assert len(json.dumps(stored)) > 64 * 1024
    assert json.dumps(stored, sort_keys=True) == json.dumps(lab["doc"]["full_model"],
                                                             sort_keys=True)
    with h5py.File(lab["path"]) as f:
        assert not [n for n in f["calibration"] if n.startswith(".")]
    again = run_labkit("calibrate", lab["path"], "--json")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["full_model"] == lab["doc"]["full_model"]


def test_calibrate_json_carries_its_noise_assumptions_and_the_matrices(lab):
    doc = lab["doc"]
    full = doc["full_model"]
    noise = full["noise"]
    assert noise["model"] == "measured"
    assert noise["gyro_bias_instability_dps"] == 0.01 and noise["bias_correlation_time_s"] == 100
    assert noise["sources"]["gyro_bias_instability_dps"] == "station units entry 'default'"
    assert noise["units"]["gyro_bias_instability_dps"] == "deg/s"
    mats = full["batch"]["matrices"]
    assert "row i is sensor axis i" in mats["convention"].lower()
    t_a = np.array(mats["accel_T"]["value"])
    k_a, r = np.array(mats["accel_K"]["value"]), np.array(mats["mounting_R"]["value"])
    assert np.allclose(t_a, k_a @ r, rtol=0, atol=1e-12)          # T = K R, as stated
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.array(mats["gyro_T"]["sigma"]).shape == (3, 3)
    assert doc["bias_kind"].startswith("bias of the full model")
    assert doc["bias_covariance_units"]["unit"] == ["m/s^2"] * 3 + ["rad/s"] * 3
    assert full["batch"]["record_test"]["flagged"] == []
    assert doc["timing"]["records"][0]["basis"] == "counter clock model"


def test_the_noise_model_and_its_figures_are_set_from_the_command_line(lab):
    out = run_labkit("calibrate", lab["path"], "--noise-model", "datasheet",
                     "--gyro-bias-instability", "0.002")
    assert out.returncode == 0, out.stderr
    assert ("noise model datasheet: white noise ARW 4.5 deg/sqrt(h), VRW 1 m/s/sqrt(h) (data "
            "sheet); bias instability 0.002 deg/s, 0 m/s^2") in out.stdout
    assert "+- is 1 sigma" in out.stdout


def _contaminate(src, dst, label, shift_s):
    """A copy of the session whose record `label` ends shift_s later: the next motion (the
    table turning towards the next record) lies inside it."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        labels = [x.decode().rstrip("\0") for x in f["segments/label"][()]]
        i = labels.index(label)
        f["segments/t_end_s"][i] = f["segments/t_end_s"][i] + shift_s
        del f["calibration"]
        f.create_group("calibration")
    return dst


def test_a_record_holding_the_next_motion_is_refused_with_its_reason(lab):
    bad = _contaminate(lab["path"], lab["base"] / "contaminated.h5", "up_px_r_m100", 0.5)
    out = run_labkit("calibrate", bad, "--json")
    assert out.returncode == 0, out.stderr
    full = json.loads(out.stdout)["full_model"]
    assert full["refused_records"] == ["up_px_r_m100"]
    check = next(c for c in full["checks"] if c["label"] == "up_px_r_m100")
    assert check["verdict"] == "refused"
    assert any(r.startswith("motion: the last 10 % of the record") for r in check["reasons"])
    assert check["table_motion"] and "telemetry shows it moving" in check["table_motion"]
    assert full["batch"]["n_segments"] == 47              # not used, and said so
    text = run_labkit("calibrate", bad)
    assert "record 'up_px_r_m100' refused: " in text.stdout


def test_a_clock_half_a_second_off_refuses_every_record_and_the_model_says_why(lab):
    """Every sample time 0.5 s late (a clock model applied wrongly): each record holds the start
    of the next motion, each is refused, and no model is fitted from what is left."""
    bad = lab["base"] / "late.h5"
    shutil.copy(lab["path"], bad)
    with h5py.File(bad, "r+") as f:
        cm = json.loads(f["imu/clock_model"][()].rstrip(b"\0"))
        cm["offset_s"] -= 0.5
        raw = json.dumps(cm).encode()
        f["imu/clock_model"][()] = np.array(raw, dtype=f["imu/clock_model"].dtype)
        del f["calibration"]
        f.create_group("calibration")
    out = run_labkit("calibrate", bad, "--json")
    assert out.returncode != 0
    assert "refused by the data checks" in out.stderr and "motion" in out.stderr
