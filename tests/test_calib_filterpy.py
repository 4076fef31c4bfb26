"""Cross-check: filterpy's UnscentedKalmanFilter with the same model, Julier sigma points
(same kappa), noise and linear measurement gives labkit's estimates."""
import importlib.util
import pathlib

import numpy as np
import pytest

pytest.importorskip("filterpy")

from labkit.calib.filter import FilterConfig, calibrate, filter_problem  # noqa: E402
from labkit.testing.synth import make_session  # noqa: E402

_BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "filter_speed.py"
_spec = importlib.util.spec_from_file_location("filter_speed", _BENCH)
filter_speed = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(filter_speed)


@pytest.mark.parametrize("n_states, yaw_rate, yaw0, rate_hz", [
    (15, 0.0, 0.0, 20.0),
    (15, 6.0, 175.0, 20.0),      # crosses +-180 deg during the record
    (9, 6.0, 6.0, 133.0),
])
def test_filterpy_gives_the_same_estimates(n_states, yaw_rate, yaw0, rate_hz):
    data, _ = make_session(2.0, rate_hz, accel_bias_mps2=(-0.013, 0.055, -0.011),
                           gyro_drift_dps=(0.17, 0.14, 0.35), yaw_rate_dps=yaw_rate,
                           attitude_deg=(0.0, 0.0, yaw0), seed=31)
    cfg = FilterConfig(n_states=n_states, accel_bias_sigma0_mps2=0.06, gyro_drift_sigma0_dps=0.5,
                       fixed_gyro_drift_dps=(0.17, 0.14, 0.35))
    ours = calibrate(data, cfg)
    ukf, xs = filter_speed.run_filterpy(filter_problem(data, cfg))
    n = n_states
    x_ours = ours.final_state[:n]
    sd = np.sqrt(np.diag(ours.final_covariance)[:n])
    if n == 15:
        # bias estimates, relative to their size
        np.testing.assert_allclose(ukf.x[9:15], x_ours[9:15], rtol=1e-6, atol=0)
    # every state, on the scale of its own uncertainty (angles compared on the circle)
    d = ukf.x - x_ours
    d[[1, 6, 8]] = (d[[1, 6, 8]] + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(d) / sd) < 1e-6
    rel = np.abs(ukf.P - ours.final_covariance[:n, :n]) / np.outer(sd, sd)
    assert rel.max() < 1e-6
