"""What an unknown mounting does to the bias estimates: a constant that no record averages away.

The filter is told the attitude of the table's inner gimbal. The IMU case sits on it turned by a
small rotation delta that nobody measured (about its x and y axes, level at table zero: the tilt;
about z: the heading). The sensors then see C(delta) times the nominal inputs, C = I - [delta x]
(labkit.sim.world.small_rotation), and a filter whose attitude is held at the table's puts the
difference into the biases:

    db_a = f_b x delta = [f_b x] delta      gravity x tilt on the horizontal accelerometers
    db_g = w_b x delta = [w_b x] delta      Earth rate x heading or tilt; table rate x tilt

f_b and w_b are the nominal body specific force and rate (Earth rate plus the table's yaw rate)
averaged over the samples the reference covers: with white noise every sample weighs the same in
the estimate. Over this record the six biases then have the covariance

    P_total = P_bb + J S J^T,   J = [[f_b x]; [w_b x]] (6 x 3),   S = diag(st^2, st^2, sh^2)

with P_bb the filter's own. The filter's response to a rotated record checks J
(tests/test_calib_mounting.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labkit.calib.data import CalibInput
from labkit.calib.models import reference_track
from labkit.core import earth


@dataclass(frozen=True)
class MountingEffect:
    """The mounting's share of the bias uncertainty over one record.

    jacobian_si: (6, 3) d(accel bias m/s^2, gyro drift rad/s) / d(rotation about x, y, z, rad).
    covariance_si: (6, 6) J S J^T in the filter's units (m/s^2, rad/s).
    """

    tilt_sigma_deg: float
    heading_sigma_deg: float
    jacobian_si: np.ndarray
    covariance_si: np.ndarray

    @property
    def accel_sigma_mps2(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance_si)[0:3])

    @property
    def gyro_sigma_dps(self) -> np.ndarray:
        return np.rad2deg(np.sqrt(np.diag(self.covariance_si)[3:6]))


def skew(v) -> np.ndarray:
    """[v x]: skew(v) @ d = v x d, over the last axis."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _yaw_rate_rps(data: CalibInput, t: np.ndarray) -> np.ndarray:
    """The table's yaw rate per sample, segments assigned as reference_track assigns them."""
    rate = np.zeros(t.size)
    taken = np.zeros(t.size, bool)
    for seg in data.segments:
        inside = (t >= seg.t_start_s) & (t <= seg.t_end_s) & ~taken
        if seg.kind == "rate":
            rate[inside] = math.radians(seg.yaw_rate_dps)
        taken |= inside
    return rate


def nominal_inputs(data: CalibInput):
    """Mean nominal body (specific force m/s^2, rate rad/s) over the covered samples."""
    t = np.asarray(data.t_s, float)
    ref, covered = reference_track(data)
    att = ref[covered, 6:9]
    c_nb = earth.dcm_ned_to_body(att[:, 0], att[:, 1], att[:, 2])
    lat, h = ref[0, 0], ref[0, 2]
    g = earth.gravity_mps2(lat, h)
    f_b = -c_nb[:, :, 2] * g                        # f^b = C_n^b (0, 0, -g)
    w_n = np.broadcast_to(earth.earth_rate_ned_rps(lat), (att.shape[0], 3)).copy()
    w_n[:, 2] += _yaw_rate_rps(data, t)[covered]    # the outer axis turns about Down
    w_b = np.einsum("nij,nj->ni", c_nb, w_n)        # w^b = C_n^b (w_ie^n + w_table^n)
    return f_b.mean(axis=0), w_b.mean(axis=0)


def mounting_effect(data: CalibInput, tilt_sigma_deg: float,
                    heading_sigma_deg: float) -> MountingEffect:
    """J S J^T of the record (module docstring) for the given 1-sigma tilt and heading."""
    f_b, w_b = nominal_inputs(data)
    jac = np.vstack([skew(f_b), skew(w_b)])          # db = [v x] delta
    s = np.diag(np.deg2rad([tilt_sigma_deg, tilt_sigma_deg, heading_sigma_deg]) ** 2)
    return MountingEffect(float(tilt_sigma_deg), float(heading_sigma_deg), jac, jac @ s @ jac.T)
