"""Calibration accuracy on synthetic records with injected biases, tolerances from the filter's
own sigma, and sigma checked against the Cramer-Rao floor of a constant bias in white noise."""
import json
import math

import numpy as np
import pytest

from labkit.calib.filter import FilterConfig, calibrate, compare_integration, free_integration
from labkit.calib.result import CalibResult, comparison_table
from labkit.testing.synth import make_session

ARW = 4.5 / 60.0          # deg/s/sqrt(Hz): the data-sheet bounds
VRW = 1.0 / 60.0          # m/s^2/sqrt(Hz)
BA = (-0.013, 0.055, -0.011)     # thesis table 4.4, m/s^2
BG = (0.17, 0.14, 0.35)          # thesis table 4.4, deg/s
SA0, SG0 = 0.06, 0.5             # data-sheet bias bounds (12 mg, 1 deg/s) as ~2-sigma priors
WIDE = FilterConfig(accel_bias_sigma0_mps2=SA0, gyro_drift_sigma0_dps=SG0)


def floors(T, sa0=SA0, sg0=SG0):
    """Posterior sigma of a constant bias seen through white noise for T s, with the prior."""
    fa = 1.0 / math.sqrt(1.0 / sa0**2 + T / VRW**2)
    fg = 1.0 / math.sqrt(1.0 / sg0**2 + T / ARW**2)
    return fa, fg


def check_against_truth(r: CalibResult, ba, bg, T, sigma_band=(0.95, 1.15)):
    """The mounting is perfect here, so the filter's own (noise) sigma must explain the errors
    and sit on the floor; the record sigma adds the mounting term on top, never less."""
    za = (r.accel_bias_mps2 - np.asarray(ba)) / r.accel_bias_noise_sigma_mps2
    zg = (r.gyro_drift_dps - np.asarray(bg)) / r.gyro_drift_noise_sigma_dps
    assert np.all(np.abs(za) < 3.0), za
    assert np.all(np.abs(zg) < 3.0), zg
    fa, fg = floors(T)
    lo, hi = sigma_band
    sa, sg = r.accel_bias_noise_sigma_mps2, r.gyro_drift_noise_sigma_dps
    assert np.all(sa / fa > lo) and np.all(sa / fa < hi)
    assert np.all(sg / fg > lo) and np.all(sg / fg < hi)
    np.testing.assert_allclose(r.accel_bias_sigma_mps2 ** 2,
                               sa ** 2 + r.accel_bias_mounting_sigma_mps2 ** 2, rtol=1e-9)
    np.testing.assert_allclose(r.gyro_drift_sigma_dps ** 2,
                               sg ** 2 + r.gyro_drift_mounting_sigma_dps ** 2, rtol=1e-9)


@pytest.mark.parametrize("rate_hz, seed", [(20.0, 11), (133.0, 12)])
def test_static_session_recovers_injected_biases(rate_hz, seed):
    T = 120.0
    data, truth = make_session(T, rate_hz, BA, BG, ARW, VRW, seed=seed)
    r = calibrate(data, WIDE)
    check_against_truth(r, BA, BG, T)
    assert r.n_samples == data.t_s.size and r.n_updates == data.t_s.size
    assert r.duration_s == pytest.approx(T)
    assert r.convergence_time_s is not None and r.convergence_time_s < T / 2


def test_yaw_rate_session_recovers_biases_and_converges_within_a_minute():
    """Thesis section 4.2: outer axis at 6 deg/s, initial yaw 6 deg, 20 Hz."""
    T = 120.0
    data, _ = make_session(T, 20.0, BA, BG, ARW, VRW, yaw_rate_dps=6.0,
                           attitude_deg=(0.0, 0.0, 6.0), seed=21)
    assert data.segments[0].kind == "rate"
    r = calibrate(data, WIDE)
    check_against_truth(r, BA, BG, T)
    assert r.convergence_time_s < 60.0
    # the yaw reference turned through 720 deg: the wrapped yaw residual stays small
    assert r.residuals["yaw_deg"]["rms"] < 0.1
    assert abs(r.final_nav_error["yaw_deg"]) < 3 * r.final_nav_sigma["yaw_deg"] + 1e-9


def test_sample_rate_does_not_buy_information_when_noise_is_a_density():
    T = 60.0
    r20 = calibrate(make_session(T, 20.0, BA, BG, ARW, VRW, seed=3)[0], WIDE)
    r133 = calibrate(make_session(T, 133.0, BA, BG, ARW, VRW, seed=3)[0], WIDE)
    np.testing.assert_allclose(r133.gyro_drift_noise_sigma_dps, r20.gyro_drift_noise_sigma_dps,
                               rtol=0.05)
    np.testing.assert_allclose(r133.accel_bias_noise_sigma_mps2, r20.accel_bias_noise_sigma_mps2,
                               rtol=0.05)


def test_appendix_a_prior_shrinks_a_large_drift_as_bayes_says():
    """With the thesis's P0 (0.005 deg/s) a 0.35 deg/s z drift is pulled toward zero by the
    factor I / (I + 1/sigma0^2), I = T / ARW^2: the filter is the Bayesian estimator."""
    T = 120.0
    data, _ = make_session(T, 20.0, BA, BG, ARW, VRW, seed=5)
    r = calibrate(data, FilterConfig(accel_bias_sigma0_mps2=None, gyro_drift_sigma0_dps=None))
    s0 = 0.005
    info = T / ARW**2
    expected = BG[2] * info / (info + 1.0 / s0**2)
    assert abs(r.gyro_drift_dps[2] - expected) < 3 * r.gyro_drift_sigma_dps[2]
    assert r.gyro_drift_noise_sigma_dps[2] == pytest.approx(1 / math.sqrt(info + 1 / s0**2),
                                                            rel=0.05)
    assert abs(r.gyro_drift_dps[2] - BG[2]) > 10 * r.gyro_drift_sigma_dps[2]
    assert any("gyro drift z" in note and "too tight" in note for note in r.notes)
    assert "note: " in r.summary_table()
    for cfg in (WIDE, FilterConfig()):                  # the default prior is the data sheet's
        assert not [n for n in calibrate(data, cfg).notes if "too tight" in n]


def test_measurement_rate_and_warm_start():
    T = 60.0
    data, _ = make_session(T, 20.0, BA, BG, ARW, VRW, seed=8)
    r = calibrate(data, FilterConfig(measurement_rate_hz=2.0, accel_bias_sigma0_mps2=SA0,
                                     gyro_drift_sigma0_dps=SG0))
    assert abs(r.n_updates - 2 * T) <= 2
    cold = calibrate(data, WIDE)
    again, _ = make_session(T, 20.0, BA, BG, ARW, VRW, seed=9)
    warm = calibrate(again, FilterConfig.warm_start(cold))
    cold2 = calibrate(again, WIDE)
    assert warm.convergence_time_s < cold2.convergence_time_s
    # the combined information is at least that of either record
    assert np.all(warm.gyro_drift_sigma_dps < cold.gyro_drift_sigma_dps)


def test_free_integration_case1_drifts_as_the_biases_say():
    T = 30.0
    # noise-free sensors, one drift at a time: the attitude runs off at the drift rate
    for axis, key in ((0, "roll_deg"), (2, "yaw_deg")):
        bg = [0.0, 0.0, 0.0]
        bg[axis] = BG[axis]
        data, _ = make_session(T, 20.0, (0, 0, 0), bg, 0.0, 0.0, seed=2)
        assert free_integration(data)["errors"][key] == pytest.approx(BG[axis] * T, rel=0.01)
    data, _ = make_session(T, 20.0, BA, BG, ARW, VRW, seed=2)
    case1 = free_integration(data)
    case2 = free_integration(data, BA, BG)
    # what is left in case 2 is the integrated noise (tilt random walk times g, ~t^2.5)
    assert case2["errors"]["position_error_m"] < case1["errors"]["position_error_m"] / 5
    assert abs(case2["errors"]["yaw_deg"]) < 4 * ARW * math.sqrt(T)


G_MPS2 = 9.79           # gravity at the synthetic site, to the two figures the bounds below need
NAV_KEYS = ("north_m", "east_m", "height_m", "v_n_mps", "v_e_mps", "v_d_mps",
            "roll_deg", "pitch_deg", "yaw_deg")


@pytest.mark.parametrize("seed", [1, 4, 5])
def test_compare_integration_four_cases(seed):
    """Thesis table 4.5 on a 60 s record, each case against what its own physics predicts."""
    T = 60.0
    data, _ = make_session(T, 20.0, BA, BG, ARW, VRW, seed=seed)
    cal = calibrate(data, WIDE)
    cases = compare_integration(data, cal)
    assert [c["case"] for c in cases] == [1, 2, 3, 4]
    assert [c["method"] for c in cases] == ["integration", "integration", "filter", "filter"]
    e = [c["errors"] for c in cases]
    for d in e:
        assert {"position_error_m", "velocity_error_mps", "attitude_error_deg"} <= set(d)
    assert cases[3]["gyro_drift_dps"] == pytest.approx(list(cal.gyro_drift_dps))
    # The noise's share of a free integration's horizontal position error, per axis (1-sigma):
    # a tilt random walk of ARW (rad/sqrt(s)) seen through g and integrated twice has variance
    # g^2 ARW^2 T^5 / 20; the accelerometer's white noise VRW^2 T^3 / 3. About 80 m at 60 s.
    arw_rad = math.radians(ARW)
    sd_noise = math.hypot(G_MPS2 * arw_rad * T ** 2.5 / math.sqrt(20), VRW * T ** 1.5 / math.sqrt(3))
    # Case 1, biases zero: the error is the biases' (1.44 km here), plus that noise; a 2-D error
    # beyond 4 sigma per axis has probability exp(-8) = 3e-4.
    clean, _ = make_session(T, 20.0, BA, BG, 0.0, 0.0, seed=seed)
    p1_clean = free_integration(clean)["errors"]["position_error_m"]
    assert abs(e[0]["position_error_m"] - p1_clean) < 4 * sd_noise, (e[0], p1_clean, sd_noise)
    # Case 2, calibrated biases: what is left is the noise and the drift estimate's own error
    # (g sigma_g T^3 / 6 per axis, sigma_g the filter's noise sigma), added in full (they are
    # not independent: the drift was estimated from this very noise), and the accelerometer
    # bias error sigma_a T^2 / 2.
    sg = math.radians(float(cal.gyro_drift_noise_sigma_dps[:2].max()))
    sa = float(cal.accel_bias_noise_sigma_mps2.max())
    sd2 = sd_noise + G_MPS2 * sg * T ** 3 / 6 + sa * T ** 2 / 2
    assert e[1]["position_error_m"] < 4 * sd2, (e[1], sd2)
    # Case 4 is the 9-state filter with the calibrated biases: its final errors must be those of
    # a consistent filter, within 4 of its own sigmas (9 components: a false alarm 9 x 6e-5).
    held = FilterConfig.from_dict({**cal.config, "n_states": 9,
                                   "fixed_accel_bias_mps2": list(cal.accel_bias_mps2),
                                   "fixed_gyro_drift_dps": list(cal.gyro_drift_dps)})
    r9 = calibrate(data, held)
    for k in NAV_KEYS:
        assert e[3][k] == pytest.approx(r9.final_nav_error[k], rel=1e-9, abs=1e-12), k
        assert abs(r9.final_nav_error[k]) < 4 * r9.final_nav_sigma[k], (k, r9.final_nav_error)
    # Case 3 holds the biases at zero. The filter is linear in the bias it is given, so case 3
    # minus case 4 is its response to the calibrated drift alone: the noise-free record's lag.
    # The calibrated z drift differs from BG[2] by ~sigma_g, so the two lags differ by that
    # fraction; 4 sigma of it plus 1 % for the filter's non-linearity.
    lag = e[2]["yaw_deg"] - e[3]["yaw_deg"]
    clean_cases = compare_integration(clean, calibrate(clean, WIDE))
    lag_clean = clean_cases[2]["errors"]["yaw_deg"] - clean_cases[3]["errors"]["yaw_deg"]
    rel = 4 * float(cal.gyro_drift_noise_sigma_dps[2]) / BG[2] + 0.01
    assert lag == pytest.approx(lag_clean, rel=rel), (lag, lag_clean)
    json.dumps(cases)
    table = comparison_table(cases)
    assert len(table.splitlines()) == 5 and "position_error_m" in table


def test_nine_state_filter_holds_the_given_biases():
    data, _ = make_session(20.0, 20.0, BA, BG, ARW, VRW, seed=6)
    r = calibrate(data, FilterConfig(n_states=9, fixed_accel_bias_mps2=BA, fixed_gyro_drift_dps=BG))
    assert r.n_states == 9 and r.convergence_time_s is None
    np.testing.assert_allclose(r.accel_bias_mps2, BA)
    np.testing.assert_allclose(r.gyro_drift_dps, BG)
    assert np.all(r.gyro_drift_sigma_dps == 0)
    assert r.final_covariance[9:, :].max() == 0.0


def test_result_json_and_summary():
    data, _ = make_session(20.0, 20.0, BA, BG, ARW, VRW, seed=7)
    r = calibrate(data, WIDE)
    d = r.to_json_dict("sessions/s1.h5")
    text = json.dumps(d)
    assert d["session"] == "sessions/s1.h5"
    assert d["accel_bias"]["unit"] == "m/s^2" and d["gyro_drift"]["unit"] == "deg/s"
    assert len(d["accel_bias"]["value"]) == 3 and len(d["gyro_drift"]["sigma"]) == 3
    assert "history" not in d and "history" in r.to_json_dict(include_history=True)
    back = CalibResult.from_json_dict(json.loads(json.dumps(r.to_json_dict(include_history=True))))
    np.testing.assert_allclose(back.gyro_drift_dps, r.gyro_drift_dps)
    np.testing.assert_allclose(back.history["nav_sigma"], r.history["nav_sigma"])
    assert back.config == r.config and FilterConfig.from_dict(back.config) == WIDE
    assert len(r.history["t_s"]) <= 2000 and r.history["t_s"][-1] == data.t_s[-1]
    assert r.history["gyro_drift_dps"].shape == (len(r.history["t_s"]), 3)
    assert set(r.residuals["yaw_deg"]) == {"mean", "std", "rms"}
    table = r.summary_table()
    lines = table.splitlines()
    assert sum(line.split()[0] in ("x", "y", "z") for line in lines if line.strip()) == 3
    mg = r.accel_bias_mps2[1] / 9.80665e-3
    assert f"{mg:+.4f}" in table
    assert f"{r.gyro_drift_dps[2] * 3600:+.3f}" in table
    assert "nan" not in text.lower()
