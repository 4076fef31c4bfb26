"""The servo model: limits honoured, exact landings, no overshoot, time-optimality, latched faults."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from labkit.sim.kinematics import (AbsoluteLimits, GimbalError, ModeLimit, ProfiledGimbal,
                                   position_phases)
from labkit.core.angles import wrap_deg as wrap180


class ManualClock:
    speed = 1.0

    def __init__(self, t=0.0):
        self.t = t

    def now(self):
        return self.t

    def sleep(self, dt):
        self.t += max(dt, 0.0)


VMAX, AMAX = 20.0, 10.0
EPS = 1e-9


def gimbal(clock, *, lo=None, hi=None, vtrip=math.inf, p0=0.0, off_acc=None):
    g = ProfiledGimbal(clock, AbsoluteLimits(50.0, 40.0, 0.0, lo, hi, vtrip), position_deg=p0,
                       limits={m: ModeLimit(VMAX, AMAX) for m in "PRAST"}
                       | {"O": ModeLimit(VMAX, off_acc or AMAX)})
    g.close_interlock(clock.now())
    return g


def sample(g, t0, t1, n=20001):
    t = np.linspace(t0, t1, n)
    return (t, *g.state(t))


def profile_duration(g, t_from, horizon=100.0):
    """First instant after which the gimbal is at rest (found from the profile-complete bit)."""
    lo, hi = t_from, t_from + horizon
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if g.profile_complete(mid)[0] else (mid, hi)
    return hi - t_from


def test_position_move_honours_limits_and_lands_at_rest():
    clock = ManualClock(1.0)
    g = gimbal(clock)
    g.demand_position(90.0, 1.0)
    g.set_mode("position", 1.0)
    clock.t = 100.0
    t, p, v, a = sample(g, 0.0, 20.0)
    assert np.all(np.abs(v) <= VMAX + EPS) and np.all(np.abs(a) <= AMAX + EPS)
    # the rate is the derivative of the position (segments join continuously)
    assert np.allclose(np.gradient(p, t), v, atol=2e-2)
    pf, vf, af = g.state(np.array([20.0]))
    assert pf[0] == pytest.approx(90.0, abs=1e-9) and vf[0] == 0.0 and af[0] == 0.0
    assert np.all(p <= 90.0 + 1e-9)  # no overshoot on arrival


def test_time_optimal_durations_match_closed_form():
    clock = ManualClock()
    # triangular: d < vmax^2 / amax = 40 -> T = 2 sqrt(d / a); trapezoidal: T = d / v + v / a
    for d, expected in ((25.0, 2 * math.sqrt(25.0 / AMAX)), (100.0, 100.0 / VMAX + VMAX / AMAX)):
        g = gimbal(clock)
        t0 = clock.now()
        g.demand_position(d, t0)
        g.set_mode("position", t0)
        clock.t = t0 + 50.0
        assert profile_duration(g, t0) == pytest.approx(expected, rel=1e-9)
        peak = np.abs(g.state(np.linspace(t0, t0 + expected, 4001))[1]).max()
        assert peak == pytest.approx(min(VMAX, math.sqrt(d * AMAX)), rel=1e-3)
        clock.t += 1.0


@settings(max_examples=150, deadline=None)
@given(d=st.floats(-170, 170), v0=st.floats(-30, 30))
def test_planner_lands_exactly_from_any_rate(d, v0):
    phases = position_phases(d, v0, VMAX, AMAX)
    p, v = 0.0, v0
    for dur, acc in phases:
        assert dur >= 0 and abs(acc) <= AMAX + EPS
        p, v = p + v * dur + 0.5 * acc * dur * dur, v + acc * dur
        assert abs(v) <= max(VMAX, abs(v0)) + 1e-6
    assert p == pytest.approx(d, abs=1e-6) and v == pytest.approx(0.0, abs=1e-6)


def test_rate_mode_reaches_6_dps_without_overshoot():
    clock = ManualClock()
    g = gimbal(clock)
    g.demand_rate(6.0, 0.0)
    g.set_mode("rate", 0.0)
    clock.t = 10.0
    t, p, v, a = sample(g, 0.0, 10.0)
    assert v.max() <= 6.0 + EPS and np.all(np.diff(v) >= -EPS)
    assert v[-1] == pytest.approx(6.0) and np.all(np.abs(a) <= AMAX + EPS)
    assert g.profile_complete(10.0) == (False, True)
    # back down through zero to -6: monotone, again no overshoot
    g.demand_rate(-6.0, 10.0)
    clock.t = 20.0
    _, _, v2, _ = sample(g, 10.0, 20.0)
    assert v2.min() >= -6.0 - EPS and np.all(np.diff(v2) <= EPS)


def test_continuous_axis_takes_shortest_path_and_limited_axis_is_clamped():
    clock = ManualClock()
    g = gimbal(clock, p0=170.0)
    g.demand_position(-170.0, 0.0)
    g.set_mode("position", 0.0)
    clock.t = 30.0
    _, p, v, _ = sample(g, 0.0, 30.0)
    assert np.all(v >= -EPS)               # went up through 180, not down through 0
    assert float(wrap180(p[-1])) == pytest.approx(-170.0, abs=1e-9)
    h = gimbal(clock, lo=-30.0, hi=30.0)
    h.demand_position(80.0, clock.t)
    h.set_mode("position", clock.t)
    clock.t += 30.0
    assert h.state(np.array([clock.t]))[0][0] == pytest.approx(30.0)
    assert h.interlock == "close"          # landing on the limit does not trip it


def test_off_brakes_at_the_off_limit_and_holds():
    clock = ManualClock()
    g = gimbal(clock, off_acc=2.0)
    g.demand_rate(10.0, 0.0)
    g.set_mode("rate", 0.0)
    g.set_mode("off", 5.0)
    clock.t = 20.0
    t, p, v, a = sample(g, 5.0, 20.0)
    stop_t = 5.0 + 10.0 / 2.0
    assert np.all(a[t < stop_t - 1e-6] == -2.0)
    assert np.all(v[t > stop_t] == 0.0)
    assert np.ptp(p[t > stop_t]) == 0.0    # holds exactly where it stopped


def test_injected_fault_aborts_and_latches_until_reset():
    clock = ManualClock()
    g = gimbal(clock)
    g.demand_rate(15.0, 0.0)
    g.set_mode("rate", 0.0)
    g.schedule_fault(4.0, "velocity trip")
    clock.t = 10.0
    t, p, v, a = sample(g, 0.0, 10.0)
    assert g.interlock == "fault" and g.fault == "velocity trip" and g.mode == "abort"
    after = t > 4.0
    assert np.all(a[after & (t < 4.0 + 15.0 / 40.0 - 1e-6)] == -40.0)   # abort at the factory limit
    assert v[-1] == 0.0
    with pytest.raises(GimbalError):
        g.close_interlock(10.0)
    with pytest.raises(GimbalError):
        g.set_mode("position", 10.0)
    g.reset_faults(11.0)
    assert g.interlock == "open"
    g.close_interlock(12.0)
    assert g.interlock == "close" and g.mode == "off"


def test_velocity_trip_when_a_ramp_crosses_vtrip():
    clock = ManualClock()
    g = gimbal(clock, vtrip=12.0)
    g.demand_rate(18.0, 0.0)
    g.set_mode("rate", 0.0)
    clock.t = 5.0
    _, _, v, _ = sample(g, 0.0, 5.0)
    assert g.fault == "velocity trip"
    assert v.max() == pytest.approx(12.0, abs=1e-3)   # tripped on crossing 12 (at t = 1.2 s)


def test_synthesis_follows_the_sine_after_the_ramp():
    clock = ManualClock()
    g = gimbal(clock)
    with pytest.raises(GimbalError):
        g.set_mode("synthesis", 0.0)        # only from position mode
    g.demand_position(10.0, 0.0)
    g.set_mode("position", 0.0)
    g.demand_oscillator(1.0, 0.4, 30.0, 0.0)
    g.set_mode("synthesis", 0.0)
    t_start = 2 * math.sqrt(10.0 / AMAX)
    clock.t = 30.0
    t, p, v, a = sample(g, 0.0, 30.0, 60001)
    assert np.allclose(np.gradient(p, t), v, atol=5e-3)        # continuous through the hand-over
    late = t > t_start + 2.5                                  # one period of ramp
    w = 2 * math.pi * 0.4
    ref = 10.0 + 1.0 * np.sin(w * (t[late] - t_start) + math.radians(30.0))
    assert np.allclose(p[late], ref, atol=1e-9)


def test_state_is_exact_for_past_instants_and_scalar_matches_vector():
    clock = ManualClock()
    g = gimbal(clock)
    g.demand_position(40.0, 0.0)
    g.set_mode("position", 0.0)
    before = g.state(np.array([0.5, 1.0, 1.5]))
    g.demand_rate(5.0, 2.0)
    g.set_mode("rate", 2.0)          # a later command does not rewrite the past
    clock.t = 10.0
    after = g.state(np.array([0.5, 1.0, 1.5]))
    assert all(np.array_equal(x, y) for x, y in zip(before, after))
    for t in (0.3, 1.7, 2.0, 2.05, 7.0):
        s = g.state_at(t)
        vec = [x[0] for x in g.state(np.array([t]))]
        assert s == pytest.approx(vec, abs=1e-12)


COMMANDS = st.one_of(
    st.tuples(st.just("position"), st.floats(-179, 179)),
    st.tuples(st.just("rate"), st.floats(-25, 25)),
    st.tuples(st.sampled_from(["off", "abort"]), st.just(0.0)),
)


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(0.05, 6.0), COMMANDS), min_size=1, max_size=8))
def test_any_command_sequence_gives_continuous_motion_within_limits(steps):
    """Commands interrupt each other mid-profile: position and rate stay continuous, the rate never
    exceeds the largest limit and the acceleration never exceeds the abort (factory) limit."""
    clock = ManualClock()
    g = gimbal(clock)
    for dt, (kind, value) in steps:
        clock.t += dt
        if kind == "position":
            g.demand_position(value, clock.t)
        elif kind == "rate":
            g.demand_rate(value, clock.t)
        g.set_mode(kind, clock.t)
    clock.t += 30.0
    t = np.linspace(0.0, clock.t, 200001)
    p, v, a = g.state(t)
    h = t[1] - t[0]
    assert np.abs(v).max() <= VMAX + 1e-9 and np.abs(a).max() <= 40.0 + 1e-9
    assert np.abs(np.diff(v)).max() <= 40.0 * h + 1e-9                  # no rate jumps
    assert np.abs(np.diff(p) - v[:-1] * h).max() <= 0.5 * 40.0 * h * h + 1e-9
    final = float(np.clip(g.demand_rate_dps, -VMAX, VMAX)) if g.mode == "rate" else 0.0
    assert v[-1] == pytest.approx(final, abs=1e-12)
    if g.mode == "position":
        assert float(wrap180(p[-1] - g.demand_position_deg)) == pytest.approx(0.0, abs=1e-9)
