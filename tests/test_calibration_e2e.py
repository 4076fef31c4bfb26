"""Calibration of sessions recorded through `labkit run` on the simulators, against the
simulator's injected truth, with tolerances from the noise model."""
import json
import math

import numpy as np
import pytest

from conftest import PROCEDURES, run_labkit
from labkit.core import earth
from labkit.session.store import SessionStore
from labkit.sim.imu_errors import ImuErrorModel, ImuTurnOn, constant_offsets

MODEL = ImuErrorModel()   # the simulator's default error model


def _short(tmp_path, name, record_s):
    text = (PROCEDURES / f"{name}.yaml").read_text()
    text = text.replace("duration_s: 600", f"duration_s: {record_s}")
    text = text.replace("duration_s: 300", f"duration_s: {record_s}")
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return p


def _wander_sigma(sigma, tau_s, t_s):
    """1-sigma of the mean of a first-order Gauss-Markov process over a record of t_s."""
    r = tau_s / t_s
    return sigma * math.sqrt(2.0 * r * (1.0 - r * (1.0 - math.exp(-1.0 / r))))


def _turn_on(truth) -> ImuTurnOn:
    t = truth["imu"]["turn_on"]
    return ImuTurnOn(**{k: np.asarray(v, float) for k, v in t.items()})


_RUNS = {}


@pytest.fixture(scope="module")
def calibrated(request, tmp_path_factory):
    name, record_s = request.param, 120
    if name in _RUNS:
        return _RUNS[name]
    tmp = tmp_path_factory.mktemp(name)
    r = run_labkit("run", _short(tmp, name, record_s), "--out", tmp, "--seed", "21",
                   "--no-calibrate", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    path = r.stdout.strip().splitlines()[-1]
    c = run_labkit("calibrate", path, "--json")
    assert c.returncode == 0, c.stderr
    s = SessionStore.open(path)
    truth = s.sim_truth
    site_lat = math.radians(-23.21132308)
    rec = [g for g in s.segments if g.kind != "warmup"][-1]
    _RUNS[name] = dict(name=name, result=json.loads(c.stdout), truth=truth,
                       duration_s=rec.t_end_s - rec.t_start_s, lat=site_lat)
    return _RUNS[name]


def _expected(c):
    """The constant offsets the record's reference motion exposes, from the realised errors."""
    if c["name"] == "yaw_rate_6dps":
        # Yaw turns about z: gravity and the vertical Earth rate stay put in the IMU frame, the
        # horizontal Earth rate averages out over whole turns.
        ez_dps = math.degrees(-earth.OMEGA_IE_RPS * math.sin(c["lat"]))
        omega = np.array([0.0, 0.0, 6.0 + ez_dps])
        g = earth.gravity_mps2(c["lat"], 641.2032368)
        gyro, accel = constant_offsets(MODEL, _turn_on(c["truth"]), omega, np.array([0, 0, -g]))
        return np.asarray(accel), np.asarray(gyro)
    z = c["truth"]["static_zero"]
    return np.asarray(z["accel_bias_mps2"]), np.asarray(z["gyro_drift_dps"])


@pytest.mark.parametrize("calibrated", ["static_133hz", "static_20hz", "yaw_rate_6dps"],
                         indirect=True)
def test_estimates_within_3_sigma_of_the_injected_truth(calibrated):
    c = calibrated
    res = c["result"]
    accel_true, gyro_true = _expected(c)
    # The simulator's bias also wanders in-run (Gauss-Markov); the filter estimates what the
    # record saw, so the truth itself is uncertain by the spread of that wander's mean.
    wa = _wander_sigma(MODEL.bias_instability_accel_mps2, MODEL.bias_corr_time_s, c["duration_s"])
    wg = _wander_sigma(MODEL.bias_instability_gyro_dps, MODEL.bias_corr_time_s, c["duration_s"])
    sa = np.hypot(res["accel_bias"]["sigma"], wa)
    sg = np.hypot(res["gyro_drift"]["sigma"], wg)
    da = np.asarray(res["accel_bias"]["value"]) - accel_true
    dg = np.asarray(res["gyro_drift"]["value"]) - gyro_true
    assert np.all(np.abs(da) < 3 * sa), (da / sa)
    assert np.all(np.abs(dg) < 3 * sg), (dg / sg)
    # and the answer is not the prior: the estimate moved far from zero where the truth is far
    assert abs(res["gyro_drift"]["value"][2]) > 10 * res["gyro_drift"]["sigma"][2]


@pytest.mark.parametrize("calibrated", ["yaw_rate_6dps"], indirect=True)
def test_yaw_rate_session_converges_within_a_minute(calibrated):
    t = calibrated["result"]["convergence_time_s"]
    assert t is not None and t < 60.0
