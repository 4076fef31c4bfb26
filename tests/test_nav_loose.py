"""Field navigator on the short simulated drive against its truth; alignment; PDOP gating."""
import math
from dataclasses import replace

import numpy as np
import pytest

from labkit.core.errors import LabkitError
from labkit.core import earth
from labkit.nav.alignment import bias_priors, heading_from_gps, level
from labkit.flows.field_data import field_data_from_scenario
from labkit.nav.loose import NavOptions, navigate


@pytest.fixture(scope="module")
def drives():
    out = {}
    for seed in (2, 4):
        data = field_data_from_scenario("short", seed=seed)
        out[seed] = (data, navigate(data), navigate(data, NavOptions(pdop_max=math.inf)))
    return out


@pytest.mark.parametrize("seed", [2, 4])
def test_error_stays_inside_the_filters_own_3_sigma(drives, seed):
    data, res, _ = drives[seed]
    te = res.truth_eval
    # A consistent filter has the horizontal error inside its 3-sigma ellipse with probability
    # 1 - exp(-4.5) = 0.989. The error is correlated over ~tau = 30 s, so a 546 s drive is only
    # ~18 independent looks: two of them outside (binomial, p = 0.011: 1.7 % chance) would
    # still be consistent, a fraction of 1 - 2/18 = 0.89. Asserted: >= 0.88.
    assert te["inside_3sigma_h"] >= 0.88
    # mean 3-state NEES of ~18 independent looks: chi2(54)/18 lies in [2.1, 4.1] at 95 %;
    # the filter is built conservative (pessimistic noise), so only an upper bound of 2x.
    assert te["nees_pos_mean"] < 8.2
    # where GPS is good the fused position is better than the raw fixes (velocity aiding)
    assert te["rms_h_good_m"] < te["raw_rms_h_good_m"]
    assert res.summary["case"] == 2


def test_result_shapes_and_gaps(drives):
    data, res, _ = drives[2]
    tr, ep = res.trajectory, res.epochs
    n = tr["t_s"].size
    assert tr["sigma_ned_m"].shape == (n, 3) and tr["vel_ned_mps"].shape == (n, 3)
    # the car moves off at 60 s: the static period the IMU shows ends before it, within the
    # detector's window (2 s) and margin (1 s)
    assert np.all(np.diff(tr["t_s"]) > 0) and 57.0 <= tr["t_s"][0] <= 60.0
    assert ep["innovation"].shape == (data.gps.t_s.size, 6)
    kinds = [(o["kind"], round(o["duration_s"])) for o in res.outages]
    assert ("no fix", 20) in [(k, d) for k, d in kinds] or ("no fix", 21) in kinds
    assert any(k == "gated" for k, _ in kinds)
    assert sum(1 for k, _ in kinds if k == "no fix") == 2
    assert {s["kind"] for s in res.segments} >= {"straight", "outage", "turn"}
    # gaps without any fix coast: the 30 s outage's error grows well past the GPS level but
    # stays inside the filter's own 95 % radius at its end
    last = [o for o in res.truth_eval["outages"] if o["kind"] == "no fix"][-1]
    assert 5.0 < last["max_error_h_m"] < last["filter_r95_end_m"] * 1.5


def test_pdop_gating_keeps_velocity_and_drops_position(drives):
    data, res, res1 = drives[2]
    ep, g = res.epochs, data.gps
    live = g.t_s > res.summary["start_s"]
    high = g.has_fix & (g.pdop > 5.0) & live
    assert high.sum() > 50
    # position gated; velocity kept (but for the odd epoch the innovation gate refuses)
    assert not ep["used_pos"][high].any()
    assert (ep["used_vel"] | ep["rejected_vel"])[high].all()
    assert ep["rejected_vel"][high].mean() < 0.02
    # case 1 (no PDOP gate) offers every fix; the innovation gate may still refuse the jump
    assert (res1.epochs["used_pos"] | res1.epochs["rejected_pos"])[high].all()
    assert res.summary["gated_position"] == int(high.sum())
    # on the PDOP-7 stretch (15 m jump) the gated error is a fraction of the fixes' own
    te = res.truth_eval
    assert te["spike_rms_h_m"] <= 0.5 * te["spike_raw_rms_h_m"]
    gv = navigate(data, NavOptions(gate_velocity=True))
    assert not gv.epochs["used_vel"][high].any()
    assert gv.summary["velocity_updates"] < res.summary["velocity_updates"]


def test_levelling_recovers_attitude_and_ties_tilt_to_bias():
    g = 9.78
    roll, pitch = math.radians(1.5), math.radians(-0.8)
    c = earth.dcm_ned_to_body(roll, pitch, 0.3)
    f = c @ np.array([0.0, 0.0, -g])
    r, p, ba, P = level(f, np.zeros(3), np.full(3, 0.06), np.full(3, 1e-4), g)
    assert r == pytest.approx(roll, abs=1e-6) and p == pytest.approx(pitch, abs=1e-6)
    # at rest f_y = -g roll + b_y and f_x = g pitch + b_x: only those sums are measured, so the
    # roll error follows the b_y error (+b_y/g) and the pitch error the b_x error (-b_x/g)
    assert P[0, 3] / math.sqrt(P[0, 0] * P[3, 3]) > 0.99
    assert P[1, 2] / math.sqrt(P[1, 1] * P[2, 2]) < -0.99
    assert math.sqrt(P[0, 0]) == pytest.approx(0.06 / g, rel=0.05)
    # the bias along gravity is seen against g; tilted 1.7 deg, the horizontal biases' 0.06
    # leaks in by sin(1.7 deg) = 0.03: ~1.8e-3 instead of the 0.06 prior
    assert math.sqrt(P[4, 4]) < 0.06 * 0.05


def test_heading_from_the_first_straight(drives):
    data, res, _ = drives[2]
    h = heading_from_gps(data, 60.0, 5.0, 1.6)
    # the IMU x axis lies along the road (mount yaw 0): its yaw is the road's 314 deg
    err = math.degrees(abs(math.remainder(h["yaw_rad"] - math.radians(314.0), 2 * math.pi)))
    assert err <= 3 * math.degrees(h["sigma_rad"])
    assert 300.0 < h["baseline_m"] <= 600.0
    assert res.summary["initial"]["attitude_source"] == "levelling + GPS course"


def test_priors_and_bad_inputs(drives):
    data, _, _ = drives[2]
    cal = {"accel_bias": {"value": [-0.01, 0.05, -0.01], "sigma": [1e-3] * 3},
           "gyro_drift": {"value": [0.17, 0.14, 0.35], "sigma": [0.004] * 3}}
    ba, sa, bg, sg, src = bias_priors(NavOptions(calibration=cal))
    assert src == "calibration" and sa[0] == pytest.approx(math.hypot(1e-3, 0.008))
    assert navigate(data, NavOptions(calibration=cal)).summary["initial"]["bias_source"] == \
        "calibration"
    with pytest.raises(LabkitError, match="accel_bias"):
        bias_priors(NavOptions(calibration={"gyro": 1}))
    given = navigate(data, NavOptions(initial_attitude_deg=(0.0, -0.49, 314.47)))
    assert given.summary["initial"]["attitude_source"] == "given"
    moving = replace(data, static_period_s=None, imu=data.imu)
    moving.gps = replace(data.gps, vel_ned_mps=data.gps.vel_ned_mps + 1.0)
    with pytest.raises(LabkitError, match="initial attitude"):
        navigate(moving)
    with pytest.raises(Exception, match="pdop_max"):
        navigate(data, NavOptions(pdop_max=-1.0))
