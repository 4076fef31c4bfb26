"""The navigator's honesty, both ways, on data its model did not make.

Drives of the vehicle simulator with the second receiver model (`short-constellation`: HDOP
0.9-2.3 where fixes are used, errors on three time scales, jumps at satellite changes,
correlated Doppler) are navigated with the navigator's defaults; consistency is checked as a
two-sided bound (a filter too confident and one too pessimistic both fail), for position,
velocity and heading. validation/navigation.py runs 25 such drives; here a few.

Bounds. A consistent filter's NEES averaged over a drive is a mean of strongly correlated
values: the receiver's slow error decorrelates in minutes, so a 540 s drive holds about two
independent looks at it per axis. Pooled over three drives, position (3 axes) has ~18 looks:
NEES/3 ~ chi2(18)/18, within [0.46, 1.76] at 95 %; the bounds asserted, [0.35, 2.0], leave room
for the navigator's model being a covering one (its defaults are stated for receivers of this
kind, not fitted to this one). A filter whose sigmas are all 1.6x too large (NEES/2.6) or
whose position sigma is 0.6x (NEES x2.8) lands outside.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labkit.flows.field_data import field_data_from_scenario
from labkit.nav.loose import NavOptions, navigate

SEEDS = (3, 11, 17)


@pytest.fixture(scope="module")
def drives():
    out = {}
    for seed in SEEDS:
        data = field_data_from_scenario("short-constellation", seed=seed)
        out[seed] = (data, navigate(data))
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_heading_stays_honest_on_the_second_receiver(drives, seed):
    """The issue's bar, per drive: heading error under 15 deg, and at least 95 % of rows inside
    the filter's own 3-sigma for position and heading."""
    _, res = drives[seed]
    te = res.truth_eval
    assert te["max_error_yaw_deg"] <= 15.0
    assert te["inside_3sigma_yaw"] >= 0.95
    assert te["inside_3sigma_h"] >= 0.95
    # the car moved along its axis: the constraint was applied and rarely refused
    nh = res.summary["nonholonomic"]
    assert nh["applied"] > 900 and nh["rejected"] < 0.02 * nh["applied"]


def test_consistency_two_sided_position_velocity_heading(drives):
    nees_p = np.mean([drives[s][1].truth_eval["nees_pos_mean"] for s in SEEDS]) / 3.0
    nees_v = np.mean([drives[s][1].truth_eval["nees_vel_mean"] for s in SEEDS]) / 3.0
    nees_y = np.mean([drives[s][1].truth_eval["nees_yaw_mean"] for s in SEEDS])
    assert 0.35 <= nees_p <= 2.0, nees_p
    # velocity: the Doppler error decorrelates in seconds, ~1000 looks a drive per axis, but
    # its model covers a range of receivers: the same wide bounds
    assert 0.35 <= nees_v <= 2.0, nees_v
    # heading: its error is the mount's and the constraint's, a handful of looks per drive
    # (chi2(10)/10 in [0.33, 2.05] at 95 %)
    assert 0.25 <= nees_y <= 2.2, nees_y


def test_the_fused_position_is_no_worse_than_the_fixes(drives):
    for s in SEEDS:
        te = drives[s][1].truth_eval
        assert te["rms_h_good_m"] < te["raw_rms_h_good_m"]


# --------------------------------------------------------------------- the GPS noise weighting

def _dop_receiver(**gps):
    """A receiver whose error is mostly white and whose geometry swings (HDOP 0.8-3.2 where
    fixes are used): the weighting of each fix by its DOP decides the innovations' size."""
    from labkit.sim.scenario import load_scenario

    sc = load_scenario("short")
    g = sc.gps.model_copy(update=dict(uere_m=0.3, tau_s=30.0, white_m=2.0, pdop_nominal=3.6,
                                      pdop_wander=2.2, wander_period_s=400.0, **gps))
    return sc.model_copy(update={"gps": g})


@pytest.fixture(scope="module")
def dop_drive():
    data = field_data_from_scenario(_dop_receiver(), seed=5)
    # the receiver's own model, its white noise not re-estimated (the estimate would hide a
    # wrong weighting by inflating it): what is tested is the weighting itself
    opts = NavOptions(gps_uere_m=0.3, gps_tau_s=30.0, gps_fast_m=0.0, gps_white_m=2.0,
                      gps_velocity_uere_mps=0.03, gps_velocity_correlated_mps=0.0,
                      gps_set_change_keep=1.0, estimate_gps_noise=False, innovation_gate=0.0)
    return data, navigate(data, opts)


def test_position_innovations_match_their_sigma_at_low_and_high_dop(dop_drive):
    """Mean squared normalised innovation of the horizontal position, per HDOP band, within
    [0.75, 1.33]: each band holds ~250 epochs of nearly white innovations (the white part is
    ~0.9 of their variance), so the mean of ~500 unit chi-square(1) values has a standard error
    of sqrt(2/500) = 0.063; the bounds are 4 standard errors. Weighting every fix as if its
    HDOP were 1, or its white noise as if it did not grow with the DOP, puts the high band
    (HDOP ~2.8) near 3 and the low one (~1.1) near 0.5."""
    data, res = dop_drive
    ep = res.epochs
    z = ep["innovation"][:, :2] / ep["innovation_sigma"][:, :2]
    used = ep["used_pos"] & np.isfinite(z).all(1)
    hd = data.gps.hdop
    lo, hi = np.nanpercentile(hd[used], [30, 70])
    for band in (used & (hd <= lo), used & (hd >= hi)):
        assert band.sum() > 150
        m = float(np.mean(z[band] ** 2))
        assert 0.75 <= m <= 1.33, (m, float(np.median(hd[band])))


# --------------------------------------------------------------------- the bias process model

def test_gyro_drift_sigma_grows_as_its_random_walk_without_aiding():
    """With no fix and no constraint the drift states only predict: their variance grows by the
    random walk's PSD times the time, PSD = 2 sigma^2 / tau of the data sheet's bias instability
    (0.01 deg/s, 100 s): 2e-6 (deg/s)^2 per second, over 300 s 6e-4 (deg/s)^2 more. Twice the
    process noise, or none, is far outside 5 %."""
    data = field_data_from_scenario("short", seed=2)
    gps = data.gps
    late = gps.t_s > 62.0
    data = replace(data, gps=replace(gps, has_fix=gps.has_fix & ~late))
    opts = NavOptions(nonholonomic=False, initial_attitude_deg=(0.0, -0.49, 314.0))
    res = navigate(data, opts)
    tr = res.trajectory
    t = tr["t_s"]
    i0, i1 = np.searchsorted(t, 70.0), np.searchsorted(t, 370.0)
    v0, v1 = tr["gyro_drift_sigma_dps"][i0] ** 2, tr["gyro_drift_sigma_dps"][i1] ** 2
    q = 2 * opts.gyro_bias_instability_dps ** 2 / opts.bias_correlation_time_s
    grown = v1 - v0
    assert grown == pytest.approx(np.full(3, q * (t[i1] - t[i0])), rel=0.05)


# --------------------------------------------------------------------- receivers' logs

def _via_sentences(data, kinds):
    """The drive's fixes as a receiver would print them (labkit's codec: the same text a log
    holds), read back through the epoch assembler: what an NMEA log gives the navigator."""
    from labkit.instruments import nmea_codec as C
    from labkit.instruments.gps_fix import EpochAssembler
    from labkit.nav.field import GpsSeries

    g = data.gps
    asm = EpochAssembler(kinds)
    fixes = []
    from datetime import date
    for i in range(g.t_s.size):
        sod = 52260.0 + float(g.t_s[i])
        fx = bool(g.has_fix[i])
        v = g.vel_ned_mps[i]
        lines = []
        if "POS" in kinds:
            lines.append(C.build_pos(sod, has_fix=fx, lat_deg=g.lat_deg[i], lon_deg=g.lon_deg[i],
                                     h_m=g.h_m[i], vel_ned_mps=v, pdop=g.pdop[i], hdop=g.hdop[i],
                                     vdop=g.vdop[i], n_sats=int(g.n_sats[i]), solution_type=0,
                                     firmware="ZX02"))
        if "GGA" in kinds:
            lines.append(C.build_gga(sod, has_fix=fx, lat_deg=g.lat_deg[i], lon_deg=g.lon_deg[i],
                                     h_m=g.h_m[i], n_sats=int(g.n_sats[i]), hdop=g.hdop[i],
                                     solution_type=0))
        if "GSA" in kinds:
            lines.append(C.build_gsa(has_fix=fx, pdop=g.pdop[i], hdop=g.hdop[i], vdop=g.vdop[i],
                                     prns=range(1, int(g.n_sats[i]) + 1)))
        if "RMC" in kinds:
            lines.append(C.build_rmc(sod, date(2006, 11, 20), has_fix=fx, lat_deg=g.lat_deg[i],
                                     lon_deg=g.lon_deg[i], vel_ned_mps=v))
        got = []
        for raw in lines:
            got += asm.feed(C.parse_line(raw), float(g.t_s[i]))
        got += asm.flush() if not got else []
        assert len(got) == 1
        fixes.append(got[0].fix)
    arr = (lambda name: np.array([getattr(f, name) for f in fixes], float))
    gps = GpsSeries(g.t_s.copy(), np.array([f.has_fix for f in fixes]), arr("lat_deg"),
                    arr("lon_deg"), arr("h_m"), np.array([f.vel_ned_mps for f in fixes], float),
                    arr("pdop"), arr("hdop"), arr("vdop"),
                    np.array([f.n_sats for f in fixes], int))
    return replace(data, gps=gps)


@pytest.fixture(scope="module")
def logs():
    data = field_data_from_scenario("short-constellation", seed=4)
    return {kinds: navigate(_via_sentences(data, kinds)).truth_eval
            for kinds in (("POS",), ("GGA", "RMC"), ("GGA", "GSA", "RMC"))}


@pytest.mark.parametrize("kinds", [("GGA", "RMC"), ("GGA", "GSA", "RMC")])
def test_nmea_logs_navigate_as_well_as_the_z12s(logs, kinds):
    """GGA+RMC has no VDOP, PDOP or vertical velocity (the model supplies the DOPs, the vertical
    velocity row is not used); GGA+GSA+RMC no vertical velocity. Both within 1.2x the RMS of the
    same drive's $PASHR,POS log, and as honest."""
    pos, te = logs[("POS",)], logs[kinds]
    assert te["rms_h_good_m"] <= 1.2 * pos["rms_h_good_m"]
    assert te["inside_3sigma_h"] >= 0.95 and te["max_error_yaw_deg"] <= 15.0
