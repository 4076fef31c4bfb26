"""NED mechanization: equilibrium at rest, agreement of the numpy and compiled forms, RK4 order,
the input hold on a tumbling table, and the Schuler oscillation."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labkit.core.angles import wrap_rad
from labkit.nav import kernels
from labkit.core import earth
from labkit.nav import strapdown
from labkit.core.site import LABSIM
from labkit.sim.world import HeldGimbal, World


def _state_at_rest(roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, site=LABSIM):
    x = np.zeros(15)
    x[0], x[1], x[2] = math.radians(site.latitude_deg), math.radians(site.longitude_deg), site.height_m
    x[6:9] = np.deg2rad([roll_deg, pitch_deg, yaw_deg])
    return x


def _world(roll=0.0, pitch=0.0, yaw=0.0, roll_rate=0.0, yaw_rate=0.0):
    return World(gimbals={"outer": HeldGimbal(yaw, yaw_rate), "middle": HeldGimbal(pitch),
                          "inner": HeldGimbal(roll, roll_rate)})


@pytest.mark.parametrize("att", [(0, 0, 0), (30, -20, 120), (-170, 60, -45), (90, 10, 300)])
def test_true_inputs_at_rest_are_an_equilibrium(att):
    w, f = _world(*att).imu_inputs(np.array([0.0]))
    dx = strapdown.nav_derivative(_state_at_rest(*att), w[0], f[0])
    assert np.all(np.abs(dx[0:3]) < 1e-15)
    assert np.all(np.abs(dx[3:6]) < 1e-12)     # m/s^2: gravity cancelled by the specific force
    assert np.all(np.abs(dx[6:9]) < 1e-15)     # rad/s: Earth rate cancelled


def test_free_fall_and_bias_signs():
    x = _state_at_rest()
    g = earth.gravity_mps2(x[0], x[2])
    dx = strapdown.nav_derivative(x, np.zeros(3), np.zeros(3))
    assert dx[5] == pytest.approx(g, rel=1e-12)           # no specific force: falls at g
    # a bias equal to the measured force cancels it: b_a enters as f_meas - b_a
    x[9:12] = [0.0, 0.0, -g]
    dx = strapdown.nav_derivative(x, np.zeros(3), np.array([0.0, 0.0, -g]))
    assert dx[5] == pytest.approx(g, rel=1e-12)
    x = _state_at_rest()
    x[14] = 0.01                                          # gyro drift enters as w_meas - b_g
    w, f = _world().imu_inputs(np.array([0.0]))
    dx = strapdown.nav_derivative(x, w[0] + [0, 0, 0.01], f[0])
    assert abs(dx[8]) < 1e-15


angles = st.floats(-math.pi, math.pi)
vec3 = st.tuples(*(st.floats(-5, 5),) * 3)


@settings(max_examples=60, deadline=None)
@given(lat=st.floats(-1.3, 1.3), lon=angles, h=st.floats(-100, 9000), v=vec3,
       roll=angles, pitch=st.floats(-1.4, 1.4), yaw=angles, ba=vec3, bg=vec3,
       gyro=vec3, accel=st.tuples(*(st.floats(-40, 40),) * 3))
def test_compiled_derivative_matches_numpy(lat, lon, h, v, roll, pitch, yaw, ba, bg, gyro, accel):
    x = np.array([lat, lon, h, *v, roll, pitch, yaw, *np.array(ba) * 0.1, *np.array(bg) * 0.01])
    ref = strapdown.nav_derivative(x, np.array(gyro), np.array(accel))
    got = kernels.nav_derivative(x, np.array(gyro), np.array(accel))
    # relative to the size of the terms that make up each rate (gravity for V_D, etc.)
    scale = np.abs(ref[:9]) + np.r_[[1e-6] * 3, [1e-3] * 3, [1e-9] * 3]
    assert np.all(np.abs(got[:9] - ref[:9]) <= 1e-11 * scale)


def test_sincos_polynomial_is_within_an_ulp():
    a = np.concatenate([np.linspace(-50, 50, 20001), [0.0, 1e-300, -1e-12, math.pi / 4]])
    s = np.array([kernels.sincos(v)[0] for v in a[::20]])
    c = np.array([kernels.sincos(v)[1] for v in a[::20]])
    assert np.max(np.abs(s - np.sin(a[::20]))) <= 2.3e-16
    assert np.max(np.abs(c - np.cos(a[::20]))) <= 2.3e-16


def test_derivative_is_vectorised_over_states():
    rng = np.random.default_rng(0)
    x = _state_at_rest() + rng.normal(0, 1, (31, 15)) * np.r_[1e-6, 1e-6, 10, [0.1] * 3,
                                                             [0.02] * 3, [0.01] * 3, [1e-3] * 3]
    g, a = np.array([0.01, -0.02, 0.03]), np.array([0.1, 0.2, -9.8])
    many = strapdown.nav_derivative(x, g, a)
    one = np.array([strapdown.nav_derivative(xi, g, a) for xi in x])
    np.testing.assert_allclose(many, one, rtol=1e-14, atol=1e-18)
    step = strapdown.rk4_step(x, g, a, g, a, 0.05)
    assert step.shape == (31, 15)


def test_constant_yaw_rate_is_followed():
    rate_hz, t_end = 20.0, 60.0
    t = np.arange(0.0, t_end + 1e-9, 1.0 / rate_hz)
    w, f = _world(yaw=6.0, yaw_rate=6.0).imu_inputs(t)
    x0 = _state_at_rest(yaw_deg=6.0)
    x, _, hist = kernels.integrate(t, w, f, x0, 100)
    yaw_ref = math.radians(6.0 + 6.0 * t_end)
    assert abs(wrap_rad(x[8] - yaw_ref)) < 1e-8
    # the Earth rate turns in the body at 6 deg/s; its linear hold errs by about
    # Omega (rate dt)^2 / 8 = 2e-10 rad/s, ~1e-8 rad of tilt over the minute
    assert np.all(np.abs(x[6:8]) < 5e-8)
    assert np.all(np.abs(x[3:6]) < 2e-5)     # that tilt times g over the minute


def test_first_order_hold_on_a_tumbling_table():
    """Rolling at 10 deg/s turns gravity in the body: holding each sample over its step would
    read it dt/2 late; the linear hold keeps the velocity error at the integration error."""
    rate_hz, t_end = 20.0, 10.0
    t = np.arange(0.0, t_end + 1e-9, 1.0 / rate_hz)
    w, f = _world(roll_rate=10.0).imu_inputs(t)
    x_lin, _, _ = kernels.integrate(t, w, f, _state_at_rest(), t.size)
    x_zoh = _state_at_rest()
    for k in range(1, t.size):
        x_zoh = strapdown.rk4_step(x_zoh, w[k], f[k], w[k], f[k], t[k] - t[k - 1])
    err_lin = np.linalg.norm(x_lin[3:6])
    err_zoh = np.linalg.norm(x_zoh[3:6])
    assert err_lin < 2e-3
    assert err_zoh > 20 * err_lin     # g * rate * dt / 2 * t_end ~ 0.4 m/s


def test_rk4_is_fourth_order():
    x0 = _state_at_rest(10.0, 5.0, 30.0)
    x0[3:6] = [20.0, -15.0, 1.0]
    gyro = np.array([0.3, -0.2, 0.5])      # rad/s: a brisk, constant body rate
    accel = np.array([1.0, 0.5, -9.0])

    def run(dt, t_end=4.0):
        t = np.arange(0.0, t_end + dt / 2, dt)
        g = np.tile(gyro, (t.size, 1))
        a = np.tile(accel, (t.size, 1))
        return kernels.integrate(t, g, a, x0, t.size)[0]

    ref = run(0.0125 / 4)
    e1 = np.abs(run(0.05)[3:9] - ref[3:9]).max()
    e2 = np.abs(run(0.025)[3:9] - ref[3:9]).max()
    assert 12.0 < e1 / e2 < 20.0     # 2^4 = 16


def test_schuler_period():
    """A tilt error at rest makes the north velocity error swing with the Schuler period."""
    lat, h = math.radians(LABSIM.latitude_deg), LABSIM.height_m
    t = np.arange(0.0, 3000.0, 1.0)
    w, f = _world().imu_inputs(t)
    x0 = _state_at_rest()
    x0[7] = 1e-4                                  # 0.1 mrad pitch error
    _, ht, hx = kernels.integrate(t, w, f, x0, 1)
    vn = hx[:, 3]
    cross = np.flatnonzero((vn[1:] > 0) != (vn[:-1] > 0))
    cross = cross[ht[cross] > 100.0]
    r_m, r_n = earth.radii_m(lat)
    half_period = math.pi * math.sqrt(math.sqrt(r_m * r_n) / earth.gravity_mps2(lat, h))
    assert ht[cross[0]] == pytest.approx(half_period, rel=0.02)


def test_nav_errors_units_and_wrap():
    ref = _state_at_rest(yaw_deg=179.0)[:9]
    x = ref.copy()
    r_m, r_n = earth.radii_m(ref[0])
    x[0] += 10.0 / (r_m + ref[2])
    x[2] += 3.0
    x[8] = math.radians(-179.0)
    e = strapdown.nav_errors(x, ref)
    assert e[0] == pytest.approx(10.0, rel=1e-9)
    assert e[2] == pytest.approx(-3.0)
    assert math.degrees(e[8]) == pytest.approx(2.0, abs=1e-9)
