"""Vehicle world: the truth is one consistent trajectory (integrating its own IMU inputs gives
it back), scenario files fail with file:line:field, and the IMU simulator runs on it."""
import math
import textwrap

import numpy as np
import pytest

from labkit.core.errors import ConfigError
from labkit.core import earth
from labkit.nav import kernels, strapdown
from labkit.sim.imu400 import ImuSimulator
from labkit.sim.scenario import load_scenario
from labkit.sim.vehicle import VehicleWorld


@pytest.fixture(scope="module")
def world():
    return VehicleWorld(load_scenario("short"))


def _free_integration_error(world, rate_hz):
    t = np.arange(0.0, world.duration_s, 1.0 / rate_hz)
    w, f = world.imu_inputs(t)
    ref = world.state(t).nav_vector()
    x0 = np.zeros(15)
    x0[:9] = ref[0]
    _, _, hist = kernels.integrate(t, w, f, x0, 1)
    return np.abs(strapdown.nav_errors(hist[:, :9], ref)).max(0)


def test_integrating_the_truth_inputs_recovers_the_trajectory(world):
    # Free (unaided, Schuler-unstable) integration over the whole 600 s drive. The only error
    # left is the RK4 step's linear hold of inputs that are C2 in time: second order in dt, so
    # 5x the rate must cut it by about 25x (asserted: > 10x), and at 100 Hz it is sub-cm.
    e20 = _free_integration_error(world, 20.0)
    e100 = _free_integration_error(world, 100.0)
    assert e100[:3].max() < 0.01                       # metres after ~5 km
    assert e100[3:6].max() < 1e-4                      # m/s
    assert np.degrees(e100[6:9]).max() < 1e-3          # deg
    assert e20[:2].max() / e100[:2].max() > 10.0


def test_velocity_and_rates_are_the_derivatives_of_position_and_attitude(world):
    t = np.linspace(70.0, 590.0, 400)
    h = 1e-3
    a, b, c = world.state(t - h), world.state(t + h), world.state(t)
    rm, rn = earth.radii_m(c.lat_rad)
    vn = (b.lat_rad - a.lat_rad) / (2 * h) * (rm + c.h_m)
    ve = (b.lon_rad - a.lon_rad) / (2 * h) * (rn + c.h_m) * np.cos(c.lat_rad)
    assert np.allclose(vn, c.vel_ned_mps[:, 0], atol=1e-5)
    assert np.allclose(ve, c.vel_ned_mps[:, 1], atol=1e-5)
    assert np.allclose((b.vel_ned_mps - a.vel_ned_mps) / (2 * h), c.accel_ned_mps2, atol=1e-4)
    dyaw = np.angle(np.exp(1j * (b.yaw_rad - a.yaw_rad))) / (2 * h)
    assert np.allclose(dyaw, world.euler_rates(t)[:, 2], atol=1e-6)


def test_parked_start_feels_gravity_and_earth_rate_only(world):
    w, f = world.imu_inputs(np.array([10.0, 30.0]))
    g = earth.gravity_mps2(world.site.lat_rad, world.site.height_m)
    assert np.allclose(np.linalg.norm(f, axis=1), g, rtol=1e-12)
    assert np.allclose(np.linalg.norm(w, axis=1), earth.OMEGA_IE_RPS, rtol=1e-9)
    st = world.state(np.array([10.0]))
    assert math.degrees(st.yaw_rad[0]) % 360 == pytest.approx(314.0, abs=1e-9)
    assert math.degrees(st.pitch_rad[0]) == pytest.approx(-0.49, abs=1e-9)


def test_antenna_sits_at_the_lever_arm(world):
    t = np.linspace(0, 600, 50)
    st, ant = world.state(t), world.antenna(t)
    rm, rn = earth.radii_m(st.lat_rad)
    d = np.column_stack([(ant.lat_rad - st.lat_rad) * (rm + st.h_m),
                         (ant.lon_rad - st.lon_rad) * (rn + st.h_m) * np.cos(st.lat_rad),
                         -(ant.h_m - st.h_m)])
    assert np.allclose(np.linalg.norm(d, axis=1), np.linalg.norm(world.lever_arm_m), atol=1e-6)
    assert ant.h_m[0] - st.h_m[0] == pytest.approx(4.9, abs=0.1)     # the mast is above


def test_imu_simulator_runs_on_a_vehicle_world(world):
    sim = ImuSimulator(world, seed=3)
    sim.start()
    try:
        words = sim._sample(np.array([100.0, 100.05]))
    finally:
        sim.stop()
    assert words.shape == (2, 8)


def _write(tmp_path, text):
    p = tmp_path / "drive.yaml"
    p.write_text(textwrap.dedent(text))
    return p


BASE = """\
name: t
start: {lat_deg: -23.2, lon_deg: -45.9, h_m: 600}
heading_deg: 10
path:
  legs:
    - straight_m: 500
motion:
  phases:
    - {speed_mps: 5, hold_s: 10}
"""


def test_scenario_errors_name_file_line_and_field(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_scenario(_write(tmp_path, BASE.replace("straight_m: 500", "straight_mm: 500")))
    assert e.value.line == 6 and "straight_mm" in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_scenario(_write(tmp_path, BASE.replace("hold_s: 10", "hold_s: 200")))
    assert "path is 500 m long" in str(e.value) and e.value.line == 8
    with pytest.raises(ConfigError) as e:
        load_scenario(_write(tmp_path, BASE.replace("speed_mps: 5", "speed_mps: 40")))
    assert "speed_mps" in e.value.field
    with pytest.raises(ConfigError):
        load_scenario(tmp_path / "missing.yaml")
    assert load_scenario(_write(tmp_path, BASE)).duration_s == pytest.approx(
        math.pi * 5 / 2 + 10)
