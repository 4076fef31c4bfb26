"""Repeatability, outliers, variance components and the rate comparison against injected truth."""
import dataclasses
import math

import numpy as np
import pytest

from labkit.core.errors import ConfigError
from labkit.core.station import PassLimits
from labkit.report.stats import (Estimate, RepeatabilityLimits, analyse, rate_comparison,
                                 repeatability, variance_components)

NOMINAL_ACCEL = np.array([-0.013, 0.055, -0.011])
NOMINAL_GYRO = np.array([0.17, 0.14, 0.35])


def est(accel, gyro, sa=1e-4, sg=1e-3, mounting="M1", session=None, serial=1, test="static",
        rate=133.0, **kw):
    return Estimate(session=session or f"{mounting}-{np.random.default_rng().integers(1e9)}",
                    imu_serial=serial, mounting_id=mounting, test_type=test, rate_hz=rate,
                    accel_bias=np.asarray(accel, float), accel_bias_sigma=np.full(3, sa),
                    gyro_drift=np.asarray(gyro, float), gyro_drift_sigma=np.full(3, sg), **kw)


def mountings(truth_a, truth_g, sa, sg, rng):
    """One estimate per mounting: the injected value plus estimation noise of the stated 1-sigma."""
    return [est(a + sa * rng.standard_normal(3), g + sg * rng.standard_normal(3), sa, sg,
                mounting=f"M{i + 1}", session=f"s{i + 1}")
            for i, (a, g) in enumerate(zip(truth_a, truth_g))]


@pytest.mark.parametrize("seed", range(5))
def test_spread_and_max_deviation_match_the_injected_ones(seed):
    rng = np.random.default_rng(seed)
    # three mountings whose biases differ by known amounts: -6 %, +2 %, +4 % (accel), gyro +-3 %
    fa = np.array([[-0.06, 0.02, 0.04], [0.03, -0.05, 0.02], [0.01, 0.0, -0.01]]).T
    fg = np.array([[0.03, -0.03, 0.0], [-0.02, 0.01, 0.01], [0.0, 0.02, -0.02]]).T
    truth_a, truth_g = NOMINAL_ACCEL * (1 + fa), NOMINAL_GYRO * (1 + fg)
    sa, sg = 2e-5, 2e-4
    r = analyse(mountings(truth_a, truth_g, sa, sg, rng))
    (g,) = r["groups"]
    for q, truth, sd in (("accel_bias", truth_a, sa), ("gyro_drift", truth_g, sg)):
        rep = g["repeatability"][q]
        mean_t = truth.mean(axis=0)
        dev_t = np.abs(truth - mean_t)
        # bounds from the noise: mean error ~ sd/sqrt(3); a deviation errs by sd sqrt(2/3);
        # the sample std of three by at most the std of the three errors (< 3 sd, p ~ 1e-4)
        assert np.allclose(rep["mean"], mean_t, atol=4 * sd / math.sqrt(3))
        assert np.allclose(rep["std"], truth.std(axis=0, ddof=1), atol=3 * sd)
        assert np.allclose(rep["max_deviation"], dev_t.max(axis=0), atol=4 * sd * math.sqrt(2 / 3))
        pct_t = 100 * dev_t.max(axis=0) / np.abs(mean_t)
        pct_tol = 100 * 4 * sd * math.sqrt(2 / 3) / np.abs(mean_t) + pct_t * 4 * sd / np.abs(mean_t)
        assert np.all(np.abs(np.asarray(rep["max_deviation_pct"]) - pct_t) <= pct_tol)
        assert rep["n_mountings"] == 3
        assert [m["mounting_id"] for m in rep["mountings"]] == ["M1", "M2", "M3"]


def test_a_near_zero_mean_never_fails_on_a_percentage():
    """The example's accelerometer x: means of ~0.0085 m/s^2 that scatter by 0.002-0.003 across
    mountings are 25-36 % of their mean; the thesis's 15 % would fail the unit. The mean is
    within 3 spreads of zero, so the percentage is information; the absolute limit decides."""
    x = np.array([0.0055, 0.0085, 0.0115])            # spread 0.003, max deviation 35 %
    ests = [est([x[i], 0.055, -9.8e-3 + 1e-4 * i], NOMINAL_GYRO, sa=5e-4, mounting=f"M{i + 1}",
                session=f"s{i}") for i in range(3)]
    rep = repeatability(ests, "accel_bias", RepeatabilityLimits())
    assert rep["max_deviation_pct"][0] > 25.0
    assert rep["pct_meaningful"][0] is False and rep["axis_percent"][0] == "information"
    # 0.0027 m/s^2 = 0.27 mg deviation, guard band 2 x its sigma, against the data sheet's 12 mg
    assert rep["limit_user"] == 12.0 and rep["user_unit"] == "mg"
    assert rep["axis_absolute"][0] == "pass" and rep["axis_verdict"][0] == "pass"
    assert rep["verdict"] == "pass"
    # the absolute limit has teeth: the station's own 0.1 mg for this unit fails it
    tight = [dataclasses.replace(e, pass_limits=PassLimits(accel_repeatability_mg=0.1),
                                 limits_source="station") for e in ests]
    rep = repeatability(tight, "accel_bias", RepeatabilityLimits())
    assert rep["axis_absolute"][0] == "fail" and rep["verdict"] == "fail"
    assert rep["limits_source"] == "station" and rep["limit_user"] == 0.1
    # a spread of 0.002 puts the mean 4 spreads out, but the spread to expect is g x 0.05 deg
    # of tilt per mounting (8.5e-3): the mean is not clear of that, the percentage informs
    x = np.array([0.0065, 0.0085, 0.0105])
    record = np.array([8.6e-3, 8.6e-3, 1e-3])          # noise 1e-3, mounting 8.5e-3 on x, y
    tilted = [dataclasses.replace(
        est([x[i], 0.055, -9.8e-3], NOMINAL_GYRO, mounting=f"M{i + 1}", session=f"t{i}"),
        accel_bias_sigma=record, accel_bias_sigma_noise=np.full(3, 1e-3),
        accel_bias_sigma_mounting=np.array([8.5e-3, 8.5e-3, 0.0]), accel_bias_spread=record)
        for i in range(3)]
    rep = repeatability(tilted, "accel_bias", RepeatabilityLimits())
    assert abs(np.mean(x)) > 3 * np.std(x, ddof=1)
    assert rep["pct_meaningful"] == [False, True, True] and rep["axis_percent"][0] == "information"


def test_the_percentage_informs_and_never_decides():
    """Gyro z at 0.35 deg/s: one mounting 25 % high moves the mean to 0.38 with a spread of
    0.05, |mean| = 7.6 spreads: the thesis's 10 % reads "fail", but the deviation is far inside
    the data sheet's 1 deg/s, and the absolute limits alone decide: pass (the rule `labkit
    history` and the end of a run use too)."""
    g = np.tile(NOMINAL_GYRO, (3, 1))
    g[2, 2] *= 1.25
    ests = [est(NOMINAL_ACCEL, g[i], sg=1e-3, mounting=f"M{i + 1}", session=f"s{i}")
            for i in range(3)]
    rep = repeatability(ests, "gyro_drift", RepeatabilityLimits())
    assert rep["pct_meaningful"][2] is True and rep["pct_reading"][2] == "fail"
    assert rep["axis_percent"][2] == "information" and rep["axis_absolute"][2] == "pass"
    assert rep["axis_verdict"] == ["pass", "pass", "pass"] and rep["pass"] is True
    loose = repeatability(ests, "gyro_drift", RepeatabilityLimits(gyro_drift_pct=30.0))
    assert loose["pct_reading"][2] == "pass" and loose["limit_pct"] == 30.0
    # the absolute repeatability limit has teeth: 100 deg/h against a 210 deg/h deviation
    tight = [dataclasses.replace(e, pass_limits=PassLimits(gyro_repeatability_deg_h=100.0))
             for e in ests]
    assert repeatability(tight, "gyro_drift", RepeatabilityLimits())["axis_verdict"][2] == "fail"


def _scattered(values_z, spread):
    """Mountings whose gyro z sits at the given multiples of `spread` from 0.35 deg/s, each
    with a predicted spread of `spread` and a record sigma of half of it."""
    return [est(NOMINAL_ACCEL, [0.17, 0.14, 0.35 + z * spread], sg=spread / 2,
                mounting=f"M{i + 1}", session=f"s{i}",
                gyro_drift_spread=np.full(3, spread), accel_bias_spread=np.full(3, 1e-4))
            for i, z in enumerate(values_z)]


def test_one_true_outlier_of_three_is_the_only_one_flagged():
    """M3 sits 8 predicted spreads from M1 and M2, which agree: its z against the mean of the
    others is 7.85 / sqrt(1 + 1/2) = 6.4 > 3. M1 and M2 lie 4 spreads from the mean of the far
    one and each other (z = 3.2): a plain leave-one-out would flag all three."""
    ests = _scattered([0.0, 0.3, 8.0], 0.01)
    rep = repeatability(ests, "gyro_drift", RepeatabilityLimits())
    assert [m["mounting_id"] for m in rep["mountings"] if m["outlier"]] == ["M3"]
    assert "combined predicted spread on z" in rep["mountings"][2]["reasons"][0]
    assert rep["outlier_z"][2] == pytest.approx(7.85 / math.sqrt(1.5), rel=1e-9)
    # one of eight, the others scattered as predicted
    rng = np.random.default_rng(4)
    z = list(rng.standard_normal(8))
    z[5] = 9.0
    rep = repeatability(_scattered(z, 0.01), "gyro_drift", RepeatabilityLimits())
    assert [m["mounting_id"] for m in rep["mountings"] if m["outlier"]] == ["M6"]


@pytest.mark.parametrize("z_target", [2.0, 2.5, 2.9, 3.1, 3.5, 4.5, 5.5, 6.0])
def test_the_outlier_rule_flags_beyond_three_sigma_and_not_below(z_target):
    """The rule flags a mounting whose leave-one-out z exceeds k = 3 (module docstring), at
    any z between 2 and 6. Eight mountings at 0 and one placed so that its z against the mean
    of the others is z_target: with equal spreads s, z = d / (s sqrt(1 + 1/8)) for a mounting d
    away from the others (which lie exactly at 0 and so are not flagged themselves)."""
    n_rest, spread = 8, 0.01
    d = z_target * math.sqrt(1.0 + 1.0 / n_rest)
    rep = repeatability(_scattered([0.0] * n_rest + [d], spread), "gyro_drift",
                        RepeatabilityLimits())
    assert rep["outlier_z"][2] == pytest.approx(z_target, rel=1e-9)
    flagged = [m["mounting_id"] for m in rep["mountings"] if m["outlier"]]
    assert flagged == ([f"M{n_rest + 1}"] if z_target > 3.0 else [])


def test_scatter_beyond_the_prediction_is_not_one_mountings_fault():
    """Three mountings 10 spreads apart from each other: every one is far from the others, so
    none is the odd one; the spread comparison says the scatter exceeds both sigmas."""
    rep = repeatability(_scattered([0.0, 10.0, 20.0], 0.01), "gyro_drift", RepeatabilityLimits())
    assert not any(m["outlier"] for m in rep["mountings"])
    cmp = rep["spread"][2]
    assert cmp["observed"] == pytest.approx(0.1)
    assert cmp["p_record"] < 0.01 and cmp["p_predicted"] < 0.01
    assert cmp["words"].startswith("larger than both")
    # same values judged with a predicted spread that covers them: explained by the wander
    wide = [dataclasses.replace(e, gyro_drift_spread=np.full(3, 0.1)) for e in
            _scattered([0.0, 10.0, 20.0], 0.01)]
    cmp = repeatability(wide, "gyro_drift", RepeatabilityLimits())["spread"][2]
    assert cmp["p_record"] < 0.01 <= cmp["p_predicted"]
    assert "within the spread predicted with the in-run wander" in cmp["words"]
    calm = repeatability(_scattered([0.0, 0.5, -0.5], 0.01), "gyro_drift", RepeatabilityLimits())
    assert calm["spread"][2]["words"] == "within what the record sigma explains"


def test_an_estimate_outside_the_data_sheet_bound_fails_the_unit():
    a = np.tile(NOMINAL_ACCEL, (3, 1))
    a[:, 1] = 0.125                                    # 12.7 mg on y: beyond +-12 mg
    ests = [est(a[i], NOMINAL_GYRO, sa=1e-5, mounting=f"M{i + 1}", session=f"s{i}")
            for i in range(3)]
    rep = repeatability(ests, "accel_bias", RepeatabilityLimits())
    assert rep["axis_bound"] == ["pass", "fail", "pass"] and rep["verdict"] == "fail"
    assert rep["mountings"][0]["within_bound"] == ["pass", "fail", "pass"]


def test_repeated_mounting_counts_by_its_mean():
    a = NOMINAL_ACCEL
    ests = [est(a, NOMINAL_GYRO, mounting="M1", session="a"),
            est(a, NOMINAL_GYRO, mounting="M1", session="b"),
            est(a * 1.1, NOMINAL_GYRO, mounting="M2", session="c")]
    rep = repeatability(ests, "accel_bias", RepeatabilityLimits())
    assert rep["n_mountings"] == 2 and rep["n_sessions"] == 3
    assert np.allclose(rep["mean"], a * 1.05)
    assert rep["mountings"][0]["sessions"] == ["a", "b"]
    # two turn-ons of one mounting average: the mean's 1-sigma shrinks by sqrt(2)
    assert np.allclose(rep["mountings"][0]["sigma"], 1e-4 / math.sqrt(2))


def test_a_deviation_within_its_uncertainty_of_the_limit_is_inconclusive():
    """Limit 1 mg (0.0098 m/s^2), largest deviation 0.0105 m/s^2 with a 1-sigma of 0.0041
    (record sigma 0.005 each, three mountings): 0.0105 - 2 x 0.0041 < 0.0098 < 0.0105, so the
    records cannot tell; with sigmas 25 times smaller the same deviation fails."""
    x = np.array([-0.0105, 0.0, 0.0105]) + 0.055
    limits = PassLimits(accel_repeatability_mg=1.0)
    for sa, verdict in ((5e-3, "inconclusive"), (2e-4, "fail")):
        ests = [est([-0.013, x[i], -0.011], NOMINAL_GYRO, sa=sa, mounting=f"M{i + 1}",
                    session=f"s{i}", pass_limits=limits) for i in range(3)]
        rep = repeatability(ests, "accel_bias", RepeatabilityLimits())
        assert rep["axis_absolute"][1] == verdict, (sa, rep["axis_absolute"])
        assert rep["verdict"] == verdict
    assert rep["pass"] is False
    assert not any(m["outlier"] for m in rep["mountings"])   # a general scatter


def test_single_mounting_has_no_verdict():
    rep = repeatability([est(NOMINAL_ACCEL, NOMINAL_GYRO)], "gyro_drift", RepeatabilityLimits())
    assert rep["pass"] is None and rep["axis_pass"] == [None] * 3
    assert rep["verdict"] == "single mounting"
    assert not rep["mountings"][0]["outlier"]


def test_variance_components_recover_the_injected_levels():
    """8 mountings x 4 turn-ons: remount, turn-on and estimation scatter of known size."""
    rng = np.random.default_rng(42)
    sd_remount, sd_turn_on, sd_est = 0.004, 0.002, 0.0005
    ests = []
    for i in range(8):
        mount = NOMINAL_ACCEL + sd_remount * rng.standard_normal(3)
        for k in range(4):
            x = mount + sd_turn_on * rng.standard_normal(3) + sd_est * rng.standard_normal(3)
            ests.append(est(x, NOMINAL_GYRO, sa=sd_est, mounting=f"M{i}", session=f"M{i}-{k}",
                            bias_instability={"accel_bias": [1e-4] * 3,
                                              "accel_bias_ci": [[8e-5, 1.3e-4]] * 3}))
    v = variance_components(ests, "accel_bias", level=0.999)
    assert v["turn_on_separable"] and v["n_mountings"] == 8 and v["n_sessions"] == 32
    for ax in v["axes"]:
        for comp, truth in (("turn_on", sd_turn_on), ("remount", sd_remount)):
            lo, hi = ax[comp]["ci"]
            assert lo <= truth <= hi, (ax["axis"], comp, ax[comp])
            assert lo < ax[comp]["std"] < hi
        assert ax["estimation"]["std"] == pytest.approx(sd_est)
        assert ax["in_run"]["std"] == pytest.approx(1e-4)
        assert ax["in_run"]["ci"] == pytest.approx([8e-5, 1.3e-4])


def test_variance_components_with_one_session_per_mounting():
    rng = np.random.default_rng(1)
    ests = mountings(NOMINAL_ACCEL * (1 + 0.03 * rng.standard_normal((3, 3))),
                     NOMINAL_GYRO * (1 + 0.03 * rng.standard_normal((3, 3))), 1e-5, 1e-4, rng)
    v = variance_components(ests, "gyro_drift")
    assert not v["turn_on_separable"]
    ax = v["axes"][0]
    assert ax["turn_on"]["std"] is None and "two or more sessions" in ax["turn_on"]["note"]
    assert "includes turn-on" in ax["remount"]["note"]
    values = np.array([e.gyro_drift[0] for e in ests])
    assert ax["remount"]["std"] == pytest.approx(
        math.sqrt(values.var(ddof=1) - 1e-8), rel=1e-9)
    assert ax["in_run"]["std"] is None           # no Allan deviation given


def test_groups_split_by_serial_test_and_rate():
    ests = [est(NOMINAL_ACCEL, NOMINAL_GYRO, serial=1, mounting="M1", session="a"),
            est(NOMINAL_ACCEL, NOMINAL_GYRO, serial=2, mounting="M1", session="b"),
            est(NOMINAL_ACCEL, NOMINAL_GYRO, serial=1, rate=20.0, mounting="M1", session="c"),
            est(NOMINAL_ACCEL, NOMINAL_GYRO, serial=1, test="yaw 6 deg/s", rate=20.0,
                mounting="M1", session="d")]
    r = analyse(ests)
    assert sorted(tuple(g["sessions"]) for g in r["groups"]) == [("a",), ("b",), ("c",), ("d",)]


def test_rate_comparison_is_table_4_2_in_kind():
    def nav(scale):
        return {k: scale * v for k, v in {"height_m": 0.004, "v_n_mps": -0.01, "v_e_mps": 0.012,
                                          "v_d_mps": 0.0035, "roll_deg": 0.057,
                                          "pitch_deg": -0.055, "yaw_deg": 0.14}.items()}
    ests = [est(NOMINAL_ACCEL, NOMINAL_GYRO, rate=20.0, session="a", convergence_time_s=90.0,
                final_nav_error=nav(1.0), final_nav_sigma=nav(2.0)),
            est(NOMINAL_ACCEL, NOMINAL_GYRO, rate=133.0, session="b", convergence_time_s=30.0,
                final_nav_error=nav(0.1), final_nav_sigma=nav(0.2)),
            est(NOMINAL_ACCEL, NOMINAL_GYRO, rate=133.0, session="c", mounting="M2",
                convergence_time_s=None, final_nav_error=nav(-0.3), final_nav_sigma=nav(0.4))]
    (cmp,) = rate_comparison(ests)
    r20, r133 = cmp["rows"]
    assert (r20["rate_hz"], r133["rate_hz"]) == (20.0, 133.0)
    assert r20["final_abs_error"]["yaw_deg"] == pytest.approx(0.14)
    assert r133["final_abs_error"]["v_n_mps"] == pytest.approx((0.001 + 0.003) / 2)
    assert r133["final_sigma"]["roll_deg"] == pytest.approx(0.057 * 0.3)
    assert r133["convergence_time_s"] == 30.0 and r133["not_converged"] == 1
    assert rate_comparison(ests[1:]) == []       # one rate only: nothing to compare


def test_limits_are_checked():
    with pytest.raises(ConfigError, match="accel_bias_pct"):
        RepeatabilityLimits(accel_bias_pct=-1)
    with pytest.raises(ConfigError, match="ci_level"):
        RepeatabilityLimits(ci_level=1.5)
