"""The vehicle world: a car on a road, as exact smooth functions of time, and what its IMU feels.

Road: curvature is piecewise linear in the distance along the road (clothoid transitions of
`transition_m` centred on each junction, which keep every leg's turn angle exact), heading is its
integral, and the plan position is a quintic Hermite spline through nodes <= 2 m apart whose
slopes and curvatures are the exact heading and curvature: C2, so the acceleration is
continuous. Height is a C2 quintic through flat knots. Speed changes are half-cosine ramps, so
the along-track acceleration is continuous too.

The plan (north, east) metres map to geodetic through the start point's radii; the true velocity
and acceleration are then the exact time derivatives of that geodetic track, and the specific
force and body rate are the NED mechanization (labkit.nav.strapdown) solved for its inputs. The car
body has no roll; its pitch follows the road grade; the IMU case sits on the body with a fixed
mount rotation. `VehicleWorld` duck-types labkit.sim.world.World for the IMU simulator
(`clock`, `site`, `imu_inputs`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BPoly

from labkit.core.clock import Clock, SimClock
from labkit.core.site import Site
from labkit.core import earth
from labkit.core.earth import euler_rate_matrix, lever_arm_offset, transport_rate_ned_rps
from labkit.sim.scenario import Motion, Road, Scenario

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(6)


class RoadGeometry:
    """Plan position, heading and curvature as functions of distance s along the road."""

    def __init__(self, road: Road, heading_deg: float):
        lengths = np.array([leg.length_m for leg in road.legs])
        kappa = np.array([leg.curvature_1pm for leg in road.legs])
        junction = np.cumsum(lengths)[:-1]
        self.length_m = float(lengths.sum())
        end = self.length_m + 1000.0                    # straight-on beyond the last leg
        half = 0.5 * road.transition_m
        ks, kv = [0.0], [kappa[0]]
        for j, s in enumerate(junction):
            ks += [s - half, s + half]
            kv += [kappa[j], kappa[j + 1]]
        ks.append(end)
        kv.append(kappa[-1])
        self._ks, self._kv = np.array(ks), np.array(kv)
        # heading at every curvature knot (integral of a linear function, piece by piece)
        psi = np.concatenate([[0.0], np.cumsum(0.5 * (self._kv[1:] + self._kv[:-1])
                                                 * np.diff(self._ks))])
        self._psi = math.radians(heading_deg) + psi
        n_cells = np.maximum(1, np.ceil(np.diff(self._ks) / 2.0).astype(int))
        nodes = np.concatenate([np.linspace(a, b, m, endpoint=False)
                                for a, b, m in zip(self._ks[:-1], self._ks[1:], n_cells)]
                               + [[end]])
        # plan position at the nodes: Gauss-Legendre over each cell (heading is a quadratic there)
        a, b = nodes[:-1], nodes[1:]
        xq = 0.5 * (b - a)[:, None] * _GAUSS_X[None, :] + 0.5 * (a + b)[:, None]
        psq = self.heading_rad(xq)
        w = 0.5 * (b - a)[:, None] * _GAUSS_W[None, :]
        north = np.concatenate([[0.0], np.cumsum((w * np.cos(psq)).sum(1))])
        east = np.concatenate([[0.0], np.cumsum((w * np.sin(psq)).sum(1))])
        ps, k = self.heading_rad(nodes), self.curvature(nodes)
        # d/ds (cos psi, sin psi) = kappa (-sin psi, cos psi)
        self._north = BPoly.from_derivatives(nodes, np.stack([north, np.cos(ps),
                                                              -k * np.sin(ps)], -1))
        self._east = BPoly.from_derivatives(nodes, np.stack([east, np.sin(ps),
                                                             k * np.cos(ps)], -1))

    def curvature(self, s):
        return np.interp(s, self._ks, self._kv)

    def heading_rad(self, s):
        s = np.asarray(s, float)
        i = np.clip(np.searchsorted(self._ks, s, side="right") - 1, 0, self._ks.size - 2)
        d = s - self._ks[i]
        slope = (self._kv[i + 1] - self._kv[i]) / (self._ks[i + 1] - self._ks[i])
        # psi = psi_i + kappa_i d + slope d^2 / 2
        return self._psi[i] + self._kv[i] * d + 0.5 * slope * d * d

    def plan(self, s):
        """(north, east) metres and their first two derivatives in s: three (2, ...) arrays."""
        return tuple(np.stack([self._north(s, nu), self._east(s, nu)]) for nu in (0, 1, 2))


class HeightProfile:
    """Height above the start along the road: flat at every knot, C2 in between."""

    def __init__(self, knots):
        d = np.array([k[0] for k in knots], float)
        h = np.array([k[1] for k in knots], float)
        if d.size == 1:
            d, h = np.array([0.0, 1.0]), np.array([h[0], h[0]])
        self._d0, self._d1, self._h0, self._h1 = d[0], d[-1], h[0], h[-1]
        self._bp = BPoly.from_derivatives(d, np.stack([h, 0 * h, 0 * h], -1))

    def __call__(self, s, nu=0):
        s = np.asarray(s, float)
        inside = (s > self._d0) & (s < self._d1)
        out = self._bp(np.clip(s, self._d0, self._d1), nu)
        if nu == 0:
            return np.where(s <= self._d0, self._h0, np.where(s >= self._d1, self._h1, out))
        return np.where(inside, out, 0.0)


class SpeedProfile:
    """Distance, speed and acceleration along the road as functions of time."""

    def __init__(self, motion: Motion):
        t, s, v = 0.0, 0.0, 0.0
        rows = []                             # (t0, duration, v0, v1, s0)
        for ph in motion.phases:
            target = v if ph.speed_mps is None else ph.speed_mps
            if target != v:
                dur = math.pi * abs(target - v) / (2.0 * motion.max_accel_mps2)
                rows.append((t, dur, v, target, s))
                t, s, v = t + dur, s + 0.5 * (v + target) * dur, target
            if ph.hold_s > 0:
                rows.append((t, ph.hold_s, v, v, s))
                t, s = t + ph.hold_s, s + v * ph.hold_s
        rows.append((t, 1e9, v, v, s))        # after the last phase: keep going (or parked)
        self._r = np.array(rows)
        self.duration_s, self.distance_m, self.final_speed_mps = t, s, v
        first = rows[0]
        # seconds parked at the start (0 if the drive starts by moving off)
        parked = first[2] == 0 and first[3] == 0 and len(rows) > 1
        self.parked_at_start_s = first[1] if parked else 0.0

    def __call__(self, t_s):
        """(s_m, v_mps, a_mps2) at t_s; before t = 0 the car waits at the start."""
        t = np.maximum(np.asarray(t_s, float), 0.0)
        i = np.clip(np.searchsorted(self._r[:, 0], t, side="right") - 1, 0, len(self._r) - 1)
        t0, dur, v0, v1, s0 = self._r[i].T
        tau = np.clip((t - t0) / dur, 0.0, 1.0)
        dv = v1 - v0
        # v = v0 + dv (1 - cos(pi tau)) / 2, and its integral and derivative
        s = s0 + v0 * (t - t0) + 0.5 * dv * dur * (tau - np.sin(np.pi * tau) / np.pi)
        v = v0 + 0.5 * dv * (1.0 - np.cos(np.pi * tau))
        a = 0.5 * dv * np.pi / dur * np.sin(np.pi * tau)
        return s, v, a


@dataclass
class VehicleState:
    """True IMU state at times t_s (SI, radians): each field (N,) or (N, 3)."""

    t_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    h_m: np.ndarray
    vel_ned_mps: np.ndarray
    accel_ned_mps2: np.ndarray        # d/dt of vel_ned
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    omega_nb_b_rps: np.ndarray        # body rate relative to NED, IMU axes
    distance_m: np.ndarray
    speed_mps: np.ndarray

    def nav_vector(self) -> np.ndarray:
        """(N, 9) lat, lon, h, V_N, V_E, V_D, roll, pitch, yaw: labkit.nav.strapdown's layout."""
        return np.column_stack([self.lat_rad, self.lon_rad, self.h_m, self.vel_ned_mps,
                                self.roll_rad, self.pitch_rad, self.yaw_rad])


@dataclass
class AntennaState:
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    h_m: np.ndarray
    vel_ned_mps: np.ndarray


@dataclass
class VehicleWorld:
    scenario: Scenario
    clock: Clock = field(default_factory=SimClock)
    site: Site = field(init=False)

    def __post_init__(self):
        sc = self.scenario
        self.site = Site(name=sc.name, latitude_deg=sc.start.lat_deg,
                         longitude_deg=sc.start.lon_deg, height_m=sc.start.h_m)
        self.road = RoadGeometry(sc.path, sc.heading_deg)
        self.height = HeightProfile(sc.path.height)
        self.speed = SpeedProfile(sc.motion)
        self.duration_s = self.speed.duration_s
        self.lever_arm_m = np.asarray(sc.lever_arm_m, float)
        self._mount = earth.dcm_ned_to_body(*np.deg2rad(sc.mount_deg))    # C_car^imu
        self._lat0, self._lon0 = math.radians(sc.start.lat_deg), math.radians(sc.start.lon_deg)
        rm0, rn0 = earth.radii_m(self._lat0)
        self._a = rm0 + sc.start.h_m                     # metres north per radian of latitude
        self._b = (rn0 + sc.start.h_m) * math.cos(self._lat0)

    def state(self, t_s) -> VehicleState:
        t = np.atleast_1d(np.asarray(t_s, float))
        s, v, a = self.speed(t)
        (pn, pe), (dn, de), (ddn, dde) = self.road.plan(s)
        hh, dh, ddh = self.height(s), self.height(s, 1), self.height(s, 2)
        lat = self._lat0 + pn / self._a
        lon = self._lon0 + pe / self._b
        h = self.scenario.start.h_m + hh
        # time derivatives of the geodetic track (chain rule through s(t))
        lat1, lat2 = dn * v / self._a, (ddn * v * v + dn * a) / self._a
        lon1, lon2 = de * v / self._b, (dde * v * v + de * a) / self._b
        h1, h2 = dh * v, ddh * v * v + dh * a
        rm, rn = earth.radii_m(lat)
        sl, cl = np.sin(lat), np.cos(lat)
        w = 1.0 - earth.E2 * sl * sl
        drm = 3.0 * earth.A_M * (1.0 - earth.E2) * earth.E2 * sl * cl / w**2.5   # dR_M/dlat
        drn = earth.A_M * earth.E2 * sl * cl / w**1.5                          # dR_N/dlat
        vn, ve, vd = (rm + h) * lat1, (rn + h) * cl * lon1, -h1
        an = (drm * lat1 + h1) * lat1 + (rm + h) * lat2
        ae = ((drn * lat1 + h1) * cl - (rn + h) * sl * lat1) * lon1 + (rn + h) * cl * lon2
        ad = -h2
        # car body: heading of the road, pitch of the grade, no roll
        yaw_c = self.road.heading_rad(s)
        pitch_c = np.arctan(dh)
        yaw_rate = self.road.curvature(s) * v
        pitch_rate = ddh * v / (1.0 + dh * dh)
        w_car = np.stack([-yaw_rate * np.sin(pitch_c), pitch_rate,
                          yaw_rate * np.cos(pitch_c)], -1)        # inverse Euler kinematics
        c_nc = earth.dcm_ned_to_body(np.zeros_like(t), pitch_c, yaw_c)
        c_nb = self._mount @ c_nc
        roll = np.arctan2(c_nb[:, 1, 2], c_nb[:, 2, 2])
        pitch = -np.arcsin(np.clip(c_nb[:, 0, 2], -1.0, 1.0))
        yaw = np.arctan2(c_nb[:, 0, 1], c_nb[:, 0, 0])
        return VehicleState(t, lat, lon, h, np.stack([vn, ve, vd], -1),
                            np.stack([an, ae, ad], -1), roll, pitch, yaw,
                            w_car @ self._mount.T, s, v)

    def imu_inputs(self, t_s):
        """True (omega_ib_b_rps, f_b_mps2), each (N, 3): the mechanization solved for them."""
        st = self.state(t_s)
        lat, h, v = st.lat_rad, st.h_m, st.vel_ned_mps
        vn, ve, vd = v.T
        rm, rn = earth.radii_m(lat)
        sl, cl, tl = np.sin(lat), np.cos(lat), np.tan(lat)
        om = earth.OMEGA_IE_RPS
        an, ae, ad = st.accel_ned_mps2.T
        f_n = np.stack([
            an + 2 * om * ve * sl - vn * vd / (rm + h) + ve**2 * tl / (rn + h),
            ae - 2 * om * (vn * sl + vd * cl) - ve * vd / (rn + h) - vn * ve * tl / (rn + h),
            ad + 2 * om * ve * cl + ve**2 / (rn + h) + vn**2 / (rm + h)
            - earth.gravity_mps2(lat, h)], -1)
        c_nb = earth.dcm_ned_to_body(st.roll_rad, st.pitch_rad, st.yaw_rad)
        w_in = earth.earth_rate_ned_rps(lat) + transport_rate_ned_rps(lat, h, v)
        w_ib = st.omega_nb_b_rps + np.einsum("nij,nj->ni", c_nb, w_in)
        return w_ib, np.einsum("nij,nj->ni", c_nb, f_n)

    def antenna(self, t_s) -> AntennaState:
        """True antenna position and Earth-referenced velocity (lever arm r, IMU axes)."""
        st = self.state(t_s)
        c_nb = earth.dcm_ned_to_body(st.roll_rad, st.pitch_rad, st.yaw_rad)
        dlat, dlon, dh = lever_arm_offset(c_nb, st.lat_rad, st.h_m, self.lever_arm_m)
        # v_ant = v + C_b^n (w_eb^b x r), w_eb = w_nb + C_n^b w_en
        w_en_b = np.einsum("nij,nj->ni", c_nb, transport_rate_ned_rps(
            st.lat_rad, st.h_m, st.vel_ned_mps))
        dv = np.einsum("nji,nj->ni", c_nb, np.cross(st.omega_nb_b_rps + w_en_b,
                                                    self.lever_arm_m))
        return AntennaState(st.lat_rad + dlat, st.lon_rad + dlon, st.h_m + dh,
                            st.vel_ned_mps + dv)

    def euler_rates(self, t_s):
        """(roll', pitch', yaw') rad/s: for checks of the attitude against its rate."""
        st = self.state(t_s)
        return np.einsum("nij,nj->ni", euler_rate_matrix(st.roll_rad, st.pitch_rad),
                         st.omega_nb_b_rps)
