"""Compensation: raw IMU samples -> specific force and rate in the IMU body frame.

Inverts the full model (labkit.calib.fullmodel) sample by sample:
    u_a = root of k_a u^2 + u - (y_a - b_a)       f_b = K_a^-1 u_a,   K_a = D_a (I + L_a)
    u_g = root of k_g u^2 + u - (y_g - b_g - G f_b)   w_b = K_g^-1 u_g,   K_g = D_g (I + N_g)
(the root near u: u = 2 c / (1 + sqrt(1 + 4 k c)), stable as k -> 0). With
in_table_frame=True the mounting rotation is removed too (R^T, then P^T): the result is then in the
table's inner gimbal frame, the frame the table's angles describe.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labkit.calib import fullmodel as fm


@dataclass
class Compensated:
    rate_dps: np.ndarray        # (N, 3)
    accel_mps2: np.ndarray      # (N, 3)
    frame: str                  # 'body' or 'table'


def _unquadratic(c, k):
    """u with u + k u^2 = c, the branch through u = c at k = 0."""
    disc = 1.0 + 4.0 * k * c
    if np.any(disc < 0):
        raise fm.FullModelError("a sample lies beyond the quadratic model's turning point: the "
                                "model does not apply at this input")
    return 2.0 * c / (1.0 + np.sqrt(disc))


def compensate(samples, model, in_table_frame: bool = False, mounting=None) -> Compensated:
    """samples: anything with rate_dps and accel_mps2 (N, 3) (a CalibInput, a session's data);
    model: a FullModel or a parameter vector (SI, fullmodel.NAMES order)."""
    p = np.asarray(getattr(model, "params", model), float)
    y_a = np.asarray(samples.accel_mps2, float)
    y_g = np.deg2rad(np.asarray(samples.rate_dps, float))
    k_a, k_g = fm.body_matrices(p)
    u_a = _unquadratic(y_a - p[fm.group_slice("accel_bias")], p[fm.group_slice("accel_quad")])
    f_b = np.linalg.solve(k_a, u_a.T).T
    c_g = y_g - p[fm.group_slice("gyro_bias")] - f_b @ fm.gsens_matrix(p).T
    w_b = np.linalg.solve(k_g, _unquadratic(c_g, p[fm.group_slice("gyro_quad")]).T).T
    if in_table_frame:
        back = fm.mount_rotation(p[fm.group_slice("mounting")]).T
        back = fm.mounting_matrix(mounting).T @ back
        f_b, w_b = f_b @ back.T, w_b @ back.T
    return Compensated(np.rad2deg(w_b), f_b, "table" if in_table_frame else "body")
