"""Sigma points, unscented transform, linear update, the compiled loop against its numpy twin,
and the positive-definiteness guard."""
import dataclasses
import math

import numpy as np
import pytest

from labkit.nav import spkf
from labkit.calib.filter import FilterConfig, calibrate
from labkit.calib.models import CIRCULAR
from labkit.testing.synth import make_session
from labkit.core.errors import LabkitError


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


@pytest.mark.parametrize("n, kappa", [(15, 0.0), (15, 1.0), (9, 0.0), (15, -12.0)])
def test_weights(n, kappa):
    wm, wc = spkf.weights(n, kappa)
    assert wm.size == 2 * n + 1
    assert wm.sum() == pytest.approx(1.0)
    assert wm[0] == pytest.approx(kappa / (n + kappa))
    assert np.all(wm[1:] == 0.5 / (n + kappa))


def test_julier_n_plus_kappa_3_has_negative_centre_weight():
    wm, _ = spkf.weights(15, 3.0 - 15)
    assert wm[0] == pytest.approx(-4.0)


@pytest.mark.parametrize("kappa", [0.0, 2.0])
def test_sigma_points_reproduce_mean_and_covariance_through_linear_map(kappa):
    n = 6
    x = np.arange(n, dtype=float)
    P = _spd(n, 1)
    chi = spkf.sigma_points(x, P, kappa)
    wm, wc = spkf.weights(n, kappa)
    A = np.random.default_rng(2).normal(size=(n, n))
    circ = np.zeros(n, bool)
    m, C = spkf.unscented_transform(chi @ A.T, wm, wc, circ, np.zeros((n, n)))
    np.testing.assert_allclose(m, A @ x, atol=1e-12)
    np.testing.assert_allclose(C, A @ P @ A.T, rtol=1e-10)


def test_wrapped_mean_across_pi():
    chi = np.array([[math.pi - 0.01], [-math.pi + 0.01], [math.pi - 0.03], [-math.pi + 0.03]])
    w = np.full(4, 0.25)
    m = spkf.wrapped_mean(chi, w, np.array([True]))
    assert abs(abs(m[0]) - math.pi) < 1e-12
    d = spkf.residual(chi, m, np.array([True]))
    assert np.all(np.abs(d) < 0.05)


def test_linear_update_is_the_textbook_kalman_update():
    n = 15
    P = _spd(n, 3) * 1e-2
    x = np.zeros(n)
    z = np.linspace(-1, 1, 9) * 0.1
    R = np.linspace(0.01, 0.09, 9)
    xn, Pn, y, nis = spkf.linear_update(x, P, z, R, np.zeros(n, bool))
    H = np.hstack([np.eye(9), np.zeros((9, 6))])
    S = H @ P @ H.T + np.diag(R)
    K = P @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(xn, K @ z, atol=1e-12)
    np.testing.assert_allclose(Pn, (np.eye(n) - K @ H) @ P, atol=1e-12)
    assert nis == pytest.approx(z @ np.linalg.solve(S, z))


def test_sigma_points_raise_filter_error_on_indefinite_covariance():
    P = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(spkf.FilterError, match="sample 7") as exc:
        spkf.sigma_points(np.zeros(3), P, 0.0, sample_index=7)
    assert isinstance(exc.value, LabkitError) and exc.value.sample_index == 7


@pytest.mark.parametrize("n_states, rate, yaw_rate", [(15, 20.0, 0.0), (15, 133.0, 6.0),
                                                      (9, 20.0, 6.0)])
def test_compiled_loop_matches_numpy_reference(n_states, rate, yaw_rate):
    data, _ = make_session(1.5, rate, accel_bias_mps2=(0.02, -0.01, 0.03),
                           gyro_drift_dps=(0.2, -0.3, 0.1), yaw_rate_dps=yaw_rate,
                           attitude_deg=(0.0, 0.0, 179.0), seed=4)
    cfg = FilterConfig(n_states=n_states, accel_bias_sigma0_mps2=0.05, gyro_drift_sigma0_dps=0.5,
                       fixed_gyro_drift_dps=(0.2, -0.3, 0.1), max_history_rows=50)
    a = calibrate(data, cfg)
    b = calibrate(data, dataclasses.replace(cfg, engine="numpy"))
    sd = np.sqrt(np.diag(b.final_covariance)[:n_states])
    assert np.max(np.abs(a.final_state[:n_states] - b.final_state[:n_states]) / sd) < 1e-7
    rel = np.abs(a.final_covariance - b.final_covariance)[:n_states, :n_states] / np.outer(sd, sd)
    assert rel.max() < 1e-7
    np.testing.assert_allclose(a.history["t_s"], b.history["t_s"])
    assert a.n_updates == b.n_updates
    # innovations are differences of nearly equal numbers: compare on the scale of R
    r_sigma = dict(zip(a.residuals, (10, 10, 30, 0.1, 0.1, 0.1, 0.05, 0.05, 0.2)))
    for key in a.residuals:
        assert abs(a.residuals[key]["rms"] - b.residuals[key]["rms"]) < 1e-7 * r_sigma[key]


def test_negative_centre_weight_failure_names_the_sample():
    """n + kappa = 1 gives W0 = -14: with a wide attitude prior and no reference for the first
    10 s, the predicted covariance goes indefinite and the guard says where, instead of
    patching P. The default kappa = 0 runs the same record."""
    data, _ = make_session(20.0, 20.0, seed=1)
    data.segments[0] = dataclasses.replace(data.segments[0], t_start_s=10.0)
    p0 = list(FilterConfig().p0_diag)
    p0[6:9] = [0.3**2] * 3
    with pytest.raises(spkf.FilterError, match=r"sample \d+ \(t = .*not positive definite") as exc:
        calibrate(data, FilterConfig(kappa=-14.0, p0_diag=tuple(p0)))
    assert 1 <= exc.value.sample_index < 200        # before the reference starts
    calibrate(data, FilterConfig(p0_diag=tuple(p0)))


def test_garbage_sample_is_reported_not_patched():
    data, _ = make_session(5.0, 20.0, seed=1)
    data.accel_mps2[10, 0] = 1e300
    with pytest.raises(spkf.FilterError, match=r"sample 10 .*non-finite"):
        calibrate(data)


def test_kernel_refuses_an_indefinite_initial_covariance():
    from labkit.nav import kernels
    from labkit.calib.filter import _KERNEL_ARGS, filter_problem

    data, _ = make_session(1.0, 20.0, seed=1)
    pb = filter_problem(data, FilterConfig())
    pb["P0"][9, 12] = pb["P0"][12, 9] = 1.0      # |correlation| >> 1
    pb["do_update"][:] = False
    out = kernels.run_filter(*(pb[k] for k in _KERNEL_ARGS))
    assert (out[0], out[1]) == (kernels.FAIL_PREDICT_CHOL, 1)


def test_circular_states():
    assert list(np.flatnonzero(CIRCULAR)) == [1, 6, 8]   # longitude, roll, yaw
