"""The simulated world: one clock, the site, the table's three gimbals, and what the IMU feels.

The table simulator commands the gimbals; the IMU simulator asks `imu_inputs(t)` for the true
angular rate and specific force in the IMU body frame at those instants.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from labkit.core.axes import AXES
from labkit.core.clock import Clock, SimClock
from labkit.core.site import LABSIM, Site
from labkit.core import earth


class Gimbal(Protocol):
    def state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position_deg, rate_dps, acceleration_dps2) at simulated times t_s (vectorised)."""

    def held_over(self, t0_s: float, t1_s: float) -> float | None:
        """The position if the axis stands still for all of [t0_s, t1_s], else None."""


class HeldGimbal:
    """A gimbal parked at a fixed angle or turning at a fixed rate; for tests and imports."""

    def __init__(self, position_deg: float = 0.0, rate_dps: float = 0.0, t0_s: float = 0.0):
        self.position_deg, self.rate_dps, self.t0_s = position_deg, rate_dps, t0_s

    def state(self, t_s):
        t = np.asarray(t_s, dtype=float)
        pos = self.position_deg + self.rate_dps * (t - self.t0_s)
        return pos, np.full_like(t, self.rate_dps), np.zeros_like(t)

    def held_over(self, t0_s: float, t1_s: float) -> float | None:
        return self.position_deg if self.rate_dps == 0 else None


def small_rotation(angles_rad) -> np.ndarray:
    """C ~ I - [delta x], a small rotation from the table's inner frame to the IMU case."""
    dx, dy, dz = angles_rad
    return np.array([[1.0, dz, -dy], [-dz, 1.0, dx], [dy, -dx, 1.0]])


@dataclass
class World:
    clock: Clock = field(default_factory=SimClock)
    site: Site = LABSIM
    gimbals: dict = field(default_factory=lambda: {a: HeldGimbal() for a in AXES})
    mount_misalignment_rad: tuple = (0.0, 0.0, 0.0)
    lever_arm_m: tuple = (0.0, 0.0, 0.0)
    _held_cache: dict = field(default_factory=dict, repr=False, compare=False)

    def table_attitude(self, t_s):
        """Gimbal (yaw, pitch, roll) in radians and their first two derivatives."""
        states = [self.gimbals[a].state(t_s) for a in AXES]
        ang, rate, acc = (np.deg2rad(np.stack([s[k] for s in states], -1)) for k in range(3))
        return ang, rate, acc

    def imu_inputs(self, t_s):
        """True (omega_ib_b_rps, f_b_mps2), each shape (N, 3), in the IMU case frame."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        held = self._held(t)
        if held is not None:
            w, f = held
            return np.broadcast_to(w, (len(t), 3)).copy(), np.broadcast_to(f, (len(t), 3)).copy()
        return self._inputs(t)

    def _held(self, t: np.ndarray):
        """The inputs of a table parked over all of t, computed once per parking position."""
        if not len(t):
            return None
        pos = []
        for a in AXES:
            held_over = getattr(self.gimbals[a], "held_over", None)
            p = held_over(float(t[0]), float(t[-1])) if held_over is not None else None
            if p is None:
                return None
            pos.append(p)
        key = tuple(pos)
        cache = self._held_cache
        if key not in cache:
            if len(cache) > 64:
                cache.clear()
            w, f = self._inputs(np.array([t[0]]))
            cache[key] = (w[0], f[0])
        return cache[key]

    def _inputs(self, t: np.ndarray):
        ang, rate, acc = self.table_attitude(t)
        yaw, pitch, roll = ang[:, 0], ang[:, 1], ang[:, 2]
        dyaw, dpitch, droll = rate[:, 0], rate[:, 1], rate[:, 2]
        ayaw, apitch, aroll = acc[:, 0], acc[:, 1], acc[:, 2]
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        # Body rate relative to NED from 3-2-1 gimbal rates (inverse Euler kinematics).
        w_nb = np.stack([droll - dyaw * sp,
                         dpitch * cr + dyaw * cp * sr,
                         -dpitch * sr + dyaw * cp * cr], -1)
        c_nb = earth.dcm_ned_to_body(roll, pitch, yaw)
        lat = self.site.lat_rad
        w_ie_b = c_nb @ earth.earth_rate_ned_rps(lat)
        g = earth.gravity_mps2(lat, self.site.height_m)
        f_b = -c_nb[:, :, 2] * g  # f = C_n^b (0, 0, -g): the table is fixed to the Earth
        r = np.asarray(self.lever_arm_m, dtype=float)
        if np.any(r):
            # d/dt of w_nb, differentiated term by term, for the tangential term of the lever arm.
            dw = np.stack([
                aroll - ayaw * sp - dyaw * dpitch * cp,
                apitch * cr - dpitch * droll * sr + ayaw * cp * sr
                - dyaw * dpitch * sp * sr + dyaw * droll * cp * cr,
                -apitch * sr - dpitch * droll * cr + ayaw * cp * cr
                - dyaw * dpitch * sp * cr - dyaw * droll * cp * sr], -1)
            f_b = f_b + np.cross(dw, r) + np.cross(w_nb, np.cross(w_nb, r))
        m = small_rotation(self.mount_misalignment_rad)
        return (w_nb + w_ie_b) @ m.T, f_b @ m.T
