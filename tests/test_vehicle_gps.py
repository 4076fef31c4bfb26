"""GPS error model: correlation time, DOP scaling, jumps, outages, velocity noise, determinism.
Tolerances are a few standard errors of each estimate, derived next to each number."""
import math

import numpy as np
import pytest

from labkit.sim.gps_errors import ScenarioGps
from labkit.sim.scenario import Scenario, load_scenario
from labkit.sim.vehicle import VehicleWorld

LONG_S = 100_000.0


def _parked(duration_s=LONG_S, **gps):
    doc = {"name": "parked", "start": {"lat_deg": -23.2, "lon_deg": -45.9, "h_m": 600.0},
           "heading_deg": 0.0, "path": {"legs": [{"straight_m": 100.0}]},
           "motion": {"phases": [{"hold_s": duration_s}]},
           "gps": {"white_m": 0.0, "pdop_wander": 0.0, **gps}}
    return VehicleWorld(Scenario.model_validate(doc))


def _unit_error(world, seed=1):
    src = ScenarioGps(world, seed)
    t = src.epoch_times()
    e = src.fixes(t)
    g = world.scenario.gps
    hd = g.hdop_fraction * g.pdop_nominal
    vd = math.sqrt(g.pdop_nominal**2 - hd**2)
    return t, e, e.error_ned_m / (g.uere_m * np.array([hd / math.sqrt(2), hd / math.sqrt(2), vd]))


def test_position_error_is_gauss_markov_with_the_configured_tau():
    t, e, u = _unit_error(_parked(tau_s=30.0))
    lag = int(round(30.0 / 0.5))
    # Over T = 1e5 s a GM of tau 30 s has N_eff ~ T / (2 tau) = 1667 independent stretches:
    # its variance estimate has a relative standard error sqrt(2 / N_eff) = 0.035, its lag-tau
    # autocorrelation about sqrt(1 / N_eff) = 0.025. Tolerances: 4 standard errors.
    assert np.allclose(u.var(0), 1.0, atol=4 * 0.035)
    rho = np.mean(u[lag:] * u[:-lag], axis=0) / u.var(0)
    assert np.allclose(rho, math.exp(-1.0), atol=4 * 0.025)
    # and it is not white: one epoch apart the correlation is exp(-0.5/30) = 0.983
    assert np.all(np.mean(u[1:] * u[:-1], axis=0) / u.var(0) > 0.95)


def test_error_scales_exactly_with_the_dops():
    # Same seed, the same random draws: the error divided by its DOP scale is identical
    # whether the geometry is good or bad.
    a = _parked(2000.0, pdop_nominal=1.5)
    b = _parked(2000.0, pdop_nominal=4.0)
    _, ea, ua = _unit_error(a, seed=9)
    _, eb, ub = _unit_error(b, seed=9)
    assert np.allclose(ua, ub, rtol=1e-9, atol=1e-9)
    assert np.nanstd(eb.error_ned_m[:, 0]) > 2.0 * np.nanstd(ea.error_ned_m[:, 0])
    assert np.all(eb.n_sats <= ea.n_sats)


def test_velocity_noise_is_white_at_the_configured_level():
    w = _parked(20_000.0, velocity_uere_mps=0.03)
    src = ScenarioGps(w, 4)
    e = src.fixes(src.epoch_times())
    g = w.scenario.gps
    hd = g.hdop_fraction * g.pdop_nominal
    # N = 40,000 white samples: the std's relative standard error is 1/sqrt(2N) = 0.0035; 5x.
    sd = e.vel_ned_mps[:, 0].std()
    assert sd == pytest.approx(0.03 * hd / math.sqrt(2), rel=5 * 0.0035)
    v = e.vel_ned_mps[:, 0]
    assert abs(np.corrcoef(v[1:], v[:-1])[0, 1]) < 5 / math.sqrt(v.size)


def test_outages_spikes_and_jumps_of_the_short_drive():
    world = VehicleWorld(load_scenario("short"))
    src = ScenarioGps(world, 11)
    t = src.epoch_times()
    e = src.fixes(t)
    out = (t >= 110) & (t < 130)
    assert not e.has_fix[out].any() and np.isnan(e.lat_deg[out]).all()
    assert (e.n_sats[out] == 3).all()
    peak = e.in_spike
    assert peak.any() and np.all(e.pdop[peak] == 7.0) and np.all(e.n_sats[peak] == 4)
    assert np.all(e.pdop[e.has_fix & ~((t >= 160) & (t < 200))] <= 3.0)
    # at the spike's peak the error is the DOP-scaled part plus the jump: 15 m horizontally
    # and 10 m down; the scaled part at PDOP 7 is ~ 1.6 * 3.85 / sqrt2 = 4.4 m per axis
    # (1 sigma), so the mean over the 36 s of peak (~2 correlation times) is the jump +- ~6 m.
    jump = np.nanmean(e.error_ned_m[peak], axis=0)
    assert math.hypot(jump[0], jump[1]) == pytest.approx(15.0, abs=12.0)
    hd = np.hypot(e.error_ned_m[:, 0], e.error_ned_m[:, 1])
    assert np.nanmedian(hd[peak]) > 3 * np.nanmedian(hd[e.has_fix & ~peak])


def test_fix_at_is_a_function_of_seed_and_time_only():
    world = VehicleWorld(load_scenario("short"))
    a, b = ScenarioGps(world, 5), ScenarioGps(world, 5)
    f1 = a.fix_at(250.0)
    a.fix_at(10.0)
    assert a.fix_at(250.0) == f1 == b.fix_at(250.0)
    e = a.fixes(np.array([10.0, 250.0]))
    assert e.lat_deg[1] == f1.lat_deg and f1.has_fix and f1.solution_type == 0
    assert ScenarioGps(world, 6).fix_at(250.0).lat_deg != f1.lat_deg
    assert not a.fix_at(115.0).has_fix


def test_receiver_clock_offset_moves_the_epochs():
    w = _parked(100.0, clock_offset_s=0.2, rate_hz=2.0)
    t = ScenarioGps(w, 1).epoch_times()
    assert np.allclose((t + 0.2) % 0.5, 0.0) and t[0] >= 0.0
