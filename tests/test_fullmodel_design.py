"""Conventions of the full model, checked against hand-derived cases and the simulator."""
import math

import numpy as np
import pytest

from labkit.calib import fullmodel as fm
from labkit.core.errors import LabkitError
from labkit.core.site import LABSIM
from labkit.core import earth
from labkit.sim.imu_errors import ImuErrorModel, SensorProcess
from labkit.sim.world import HeldGimbal, World

from fullmodel_cases import MOUNT_RAD, errors_only, unit

G = float(earth.gravity_mps2(LABSIM.lat_rad, LABSIM.height_m))


def one(angles=(0, 0, 0), rate=0.0):
    return fm.design_moments([angles], [rate], dwell_s=1.0)


def test_level_table_reads_minus_g_on_z_and_the_earth_rate():
    y = fm.predict(np.zeros(fm.N_PARAMS), one())[0]
    assert y[:3] == pytest.approx([0.0, 0.0, -G], abs=1e-12)
    om = earth.OMEGA_IE_RPS
    assert y[3:] == pytest.approx([om * math.cos(LABSIM.lat_rad), 0.0,
                                   -om * math.sin(LABSIM.lat_rad)], abs=1e-15)


def test_mounting_rotation_about_y_tilts_x_up():
    # R = exp(-[theta x]): a rotation of the case by +theta about y (nose up) makes the level
    # x accelerometer read +g sin(theta), the specific force pointing up.
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("mounting")] = (0.0, 1e-3, 0.0)
    y = fm.predict(p, one())[0]
    assert y[0] == pytest.approx(G * math.sin(1e-3), rel=1e-12)
    assert y[2] == pytest.approx(-G * math.cos(1e-3), rel=1e-12)


def test_x_up_reads_plus_g_and_nonorthogonality_yx_couples_it_into_y():
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("accel_nonorth")] = (2e-3, 0.0, 0.0)     # yx
    p[fm.group_slice("accel_scale")] = (0.0, 0.01, 0.0)
    y = fm.predict(p, one((0, 90, 0)))[0]
    assert y[0] == pytest.approx(G, rel=1e-12)
    assert y[1] == pytest.approx(1.01 * 2e-3 * G, rel=1e-9)   # D (I + L): row y = 1.01 (yx, 1, 0)


def test_x_up_outer_turning_positive_is_a_negative_x_rate_and_misalignment_xy_reads_it():
    r = 100.0
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("gyro_misalign")] = (0, 0, 1e-3, 0, 0, 0)     # yx
    y = fm.predict(p, fm.design_moments([(0, 90, 0)], [r], dwell_s=3.6))[0]
    # over whole turns the horizontal earth rate averages out; the vertical part stays on x
    w_up = -earth.OMEGA_IE_RPS * math.sin(LABSIM.lat_rad)           # about Down, along -x
    assert y[3] == pytest.approx(-math.radians(r) - w_up, rel=1e-3)
    assert y[4] == pytest.approx(1e-3 * y[3], rel=1e-2)


def test_quadratic_and_bias_differ_in_up_down_and_horizontal_positions():
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("accel_quad")] = (2e-4, 0, 0)
    p[fm.group_slice("accel_bias")] = (0.01, 0, 0)
    y = fm.predict(p, fm.design_moments([(0, 90, 0), (0, -90, 0), (0, 0, 0)], dwell_s=1.0))
    assert y[:, 0] == pytest.approx([G + 2e-4 * G ** 2 + 0.01, -G + 2e-4 * G ** 2 + 0.01, 0.01],
                                    rel=1e-12)


def test_reference_inputs_equal_the_simulated_world():
    t = np.linspace(0.0, 3.0, 50)
    for angles, rate in (((10, 20, 30), 0.0), ((0, 90, 0), 150.0), ((-40, -45, 170), -50.0)):
        world = World(gimbals={"outer": HeldGimbal(angles[0], rate),
                               "middle": HeldGimbal(angles[1]), "inner": HeldGimbal(angles[2])})
        w_ref, f_ref = world.imu_inputs(t)
        w, f = fm.reference_inputs(t, angles, rate, 0.0, LABSIM)
        assert np.abs(w - w_ref).max() < 1e-15 and np.abs(f - f_ref).max() < 1e-12


def test_model_equals_the_simulator_for_its_truth_exactly():
    u = unit(errors_only(), seed=1, dwell_s=3.0)
    mom = fm.interval_moments(u.data)
    y = fm.interval_means(u.data, mom)
    p = fm.truth_params(u.truth, MOUNT_RAD)
    assert np.abs(y - fm.predict(p, mom)).max() < 1e-11


def test_rotation_vector_inverts_mount_rotation():
    th = np.array([0.3, -0.2, 0.1])
    r = fm.mount_rotation(th)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-15) and np.linalg.det(r) == pytest.approx(1)
    assert fm.rotation_vector(r) == pytest.approx(th, abs=1e-14)
    assert np.allclose(fm.mount_rotation([1e-9, 0, 0]), np.eye(3) - fm.skew([1e-9, 0, 0]))


def test_params_from_matrices_round_trips():
    rng = np.random.default_rng(3)
    p = rng.normal(0, 1, fm.N_PARAMS) * fm.TYPICAL
    p[fm.group_slice("gyro_gsens")] = 0
    g = lambda name: p[fm.group_slice(name)]                      # noqa: E731
    q = fm.params_from_matrices(fm.accel_matrix(p), fm.gyro_matrix(p), g("accel_quad"),
                                g("gyro_quad"), g("accel_bias"), g("gyro_bias"))
    assert q == pytest.approx(p, abs=1e-14)


def test_design_condition_static_is_good_and_static_cannot_give_gyro_scale():
    faces = [(0, 0, 0), (0, 90, 0), (0, -90, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180)]
    c = fm.design_condition(faces, groups=fm.STATIC_GROUPS)
    assert 1.0 <= c < 10.0
    assert fm.design_condition(faces, groups=fm.FULL_GROUPS) > 1e8
    # level only: the accelerometers cannot tell tilt from horizontal bias; only the gyros'
    # earth-rate reading (4e-3 deg/s) separates them, four orders of magnitude worse
    assert fm.design_condition([(0, 0, 0), (90, 0, 0)], groups=("accel_bias", "mounting")) > 1e4


def test_unknown_group_is_named():
    with pytest.raises(fm.FullModelError, match="accel_sclae"):
        fm.param_index(["accel_sclae"])


def test_error_model_from_mapping_validates_and_truth_is_exposed():
    m = ImuErrorModel.from_mapping({"scale_factor_gyro": [0.001, 0.002, 0.003],
                                    "nonlinearity_gyro_fs": 0.001})
    assert m.scale_factor_gyro == (0.001, 0.002, 0.003)
    for bad, msg in (({"scale_factor_gyr": [0, 0, 0]}, "unknown field 'scale_factor_gyr'"),
                     ({"scale_factor_gyro": [0, 0]}, "needs 3 numbers"),
                     ({"arw_deg_rthr": -1.0}, "must be >= 0"),
                     ({"vrw_mps_rthr": float("nan")}, "finite"),
                     ({"bias_corr_time_s": "long"}, "expected a number")):
        with pytest.raises(LabkitError, match=msg):
            ImuErrorModel.from_mapping(bad)
    turn_on = m.draw_turn_on(np.random.default_rng(0))
    truth = SensorProcess(m, turn_on, 133.0, 0.0, 0).to_truth_dict()
    assert truth["scale_factor_gyro"] == [0.001, 0.002, 0.003]
    assert truth["quadratic_gyro_per_dps"] == pytest.approx([0.001 / 200.0] * 3)
    assert np.array(truth["misalignment_gyro"]).shape == (3, 3)
