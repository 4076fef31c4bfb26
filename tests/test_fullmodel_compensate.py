"""Compensation inverts the full model."""
from types import SimpleNamespace

import numpy as np
import pytest

from labkit.calib import fullmodel as fm
from labkit.calib.compensate import compensate
from labkit.core.site import LABSIM

from fullmodel_cases import MOUNT_RAD, errors_only, unit


def per_sample(w, f):
    outer = lambda x: np.einsum("ni,nj->nij", x, x)          # noqa: E731
    n = len(w)
    return fm.Moments(w, outer(w), f, outer(f), np.zeros(n), np.ones(n), np.ones(n))


def test_compensation_inverts_the_forward_model_sample_by_sample():
    rng = np.random.default_rng(4)
    p = rng.normal(0, 1, fm.N_PARAMS) * fm.TYPICAL
    t = np.arange(300) / 133.0
    w, f = fm.reference_inputs(t, (10, 20, 30), 120.0, 0.0, LABSIM)
    y = fm.predict(p, per_sample(w, f))
    c = compensate(SimpleNamespace(accel_mps2=y[:, :3], rate_dps=np.rad2deg(y[:, 3:])), p,
                   in_table_frame=True)
    assert np.abs(c.accel_mps2 - f).max() < 1e-12
    assert np.abs(np.deg2rad(c.rate_dps) - w).max() < 1e-14
    body = compensate(SimpleNamespace(accel_mps2=y[:, :3], rate_dps=np.rad2deg(y[:, 3:])), p)
    r = fm.mount_rotation(p[fm.group_slice("mounting")])
    assert np.abs(body.accel_mps2 - f @ r.T).max() < 1e-12 and body.frame == "body"


def test_compensating_simulated_data_with_its_truth_gives_the_true_inputs():
    u = unit(errors_only(), seed=3, dwell_s=2.0)
    c = compensate(u.data, fm.truth_params(u.truth, MOUNT_RAD), in_table_frame=True)
    seg = u.data.segments[6]
    sel = (u.data.t_s >= seg.t_start_s) & (u.data.t_s <= seg.t_end_s)
    roll, pitch, yaw = seg.attitude_deg
    w, f = fm.reference_inputs(u.data.t_s[sel], (yaw, pitch, roll), 0.0, seg.t_start_s, LABSIM)
    assert np.abs(c.accel_mps2[sel] - f).max() < 1e-10
    assert np.abs(np.deg2rad(c.rate_dps[sel]) - w).max() < 1e-12


def test_input_beyond_the_quadratic_turning_point_is_refused():
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("accel_quad")] = (-0.01, 0, 0)              # turning point at 25 m/s^2 out
    with pytest.raises(fm.FullModelError, match="turning point"):
        compensate(SimpleNamespace(accel_mps2=np.array([[30.0, 0, 0]]),
                                   rate_dps=np.zeros((1, 3))), p)
