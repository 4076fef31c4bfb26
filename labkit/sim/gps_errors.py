"""Stand-alone GPS receiver errors for a vehicle world: what the fixes report at each epoch.

Model (per epoch t, DOPs continuous in time, reported rounded to 0.1):
  PDOP(t)  = pdop_nominal + pdop_wander sin(2 pi t / wander_period + phase), raised inside each
             spike window to the spike's pdop (half-cosine ramps of ramp_s at both ends);
  HDOP     = hdop_fraction PDOP, VDOP = sqrt(PDOP^2 - HDOP^2);
  scale    s(t) = (HDOP/sqrt2, HDOP/sqrt2, VDOP) per N, E, D (so HDOP^2 = (s_N^2 + s_E^2)/1);
  position error e = uere s u(t) + white s w + jump,  u: unit first-order Gauss-Markov per axis
             with correlation time tau_s, w: unit white, jump: the spike's offset while it is at
             its peak (only then is PDOP at the spike value, so a PDOP gate removes it whole);
  velocity error = velocity_uere s w_v (Doppler: white, centimetres per second);
  satellites n = clip(round(4 + 15 / PDOP^2), 4, 12): 8 at PDOP 1.9, 4 at PDOP >= 5;
  inside an outage: no fix (position, velocity and DOPs NaN), 3 satellites.

Every random quantity lives on a fixed grid of GRID_S over the drive, drawn once from the
seed: `fix_at(t)` and `fixes(t)` read the grid cell holding t, so a value depends on the seed
and the time only, never on who asks or in what order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from labkit.core import earth
from labkit.sim.gps_truth import GpsFixTruth

GRID_S = 0.1
MARGIN_S = 120.0
SQRT2 = math.sqrt(2.0)


@dataclass
class GpsEpochs:
    """Many epochs at once (vectorised `fix_at`): arrays over epochs, SI and degrees."""

    t_s: np.ndarray
    has_fix: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h_m: np.ndarray
    vel_ned_mps: np.ndarray          # (M, 3)
    pdop: np.ndarray
    hdop: np.ndarray
    vdop: np.ndarray
    n_sats: np.ndarray
    true_lat_deg: np.ndarray
    true_lon_deg: np.ndarray
    true_h_m: np.ndarray
    true_vel_ned_mps: np.ndarray
    error_ned_m: np.ndarray          # reported minus true antenna position, metres (NaN: no fix)
    in_spike: np.ndarray             # at a spike's peak (position jumped)


class ScenarioGps:
    """The receiver of a vehicle world: implements labkit.sim.gps_truth.GpsTruthSource."""

    def __init__(self, world, seed: int | np.random.SeedSequence | None = None):
        self.world = world
        self.model = g = world.scenario.gps
        seq = (seed if isinstance(seed, np.random.SeedSequence)
               else np.random.SeedSequence(world.scenario.seed if seed is None else seed))
        s_gm, s_white, s_vel, s_jump, s_phase = seq.spawn(5)
        n = int(math.ceil((world.duration_s + MARGIN_S) / GRID_S)) + 1
        phi = math.exp(-GRID_S / g.tau_s)
        # unit Gauss-Markov: u_k = phi u_(k-1) + sqrt(1 - phi^2) n_k, started stationary
        drive = np.random.default_rng(s_gm).standard_normal((n, 3))
        drive[0] /= math.sqrt(1.0 - phi * phi)
        self._u = lfilter([math.sqrt(1.0 - phi * phi)], [1.0, -phi], drive, axis=0)
        self._w = np.random.default_rng(s_white).standard_normal((n, 3))
        self._wv = np.random.default_rng(s_vel).standard_normal((n, 3))
        self._phase = float(np.random.default_rng(s_phase).uniform(0, 2 * math.pi))
        rng = np.random.default_rng(s_jump)
        self._jumps = []
        for sp in g.pdop_spikes:
            az = rng.uniform(0, 2 * math.pi)
            if sp.jump_azimuth_deg is not None:
                az = math.radians(sp.jump_azimuth_deg)
            self._jumps.append(np.array([sp.jump_m * math.cos(az), sp.jump_m * math.sin(az),
                                         sp.jump_down_m]))

    # -- deterministic parts -----------------------------------------------------------------
    def pdop(self, t_s):
        """Continuous PDOP (NaN-free; outages are applied by `fixes`), and the spike peak mask."""
        g = self.model
        t = np.asarray(t_s, float)
        p = g.pdop_nominal + g.pdop_wander * np.sin(2 * np.pi * t / g.wander_period_s
                                                    + self._phase)
        peak = np.zeros(t.shape, bool)
        for sp in g.pdop_spikes:
            if sp.ramp_s > 0:
                up = np.clip((t - sp.start_s) / sp.ramp_s, 0, 1)
                down = np.clip((sp.end_s - t) / sp.ramp_s, 0, 1)
                w = 0.5 * (1 - np.cos(np.pi * np.minimum(up, down)))
            else:
                w = ((t >= sp.start_s) & (t < sp.end_s)).astype(float)
            w = np.where((t >= sp.start_s) & (t < sp.end_s), w, 0.0)
            p = np.maximum(p, p + (sp.pdop - p) * w)
            peak |= w >= 1.0
        return p, peak

    def _jump(self, t):
        out = np.zeros(t.shape + (3,))
        for sp, j in zip(self.model.pdop_spikes, self._jumps):
            inner = (t >= sp.start_s + sp.ramp_s) & (t < sp.end_s - sp.ramp_s)
            out[inner] += j
        return out

    def in_outage(self, t_s):
        t = np.asarray(t_s, float)
        out = np.zeros(t.shape, bool)
        for w in self.model.outages:
            out |= (t >= w.start_s) & (t < w.end_s)
        return out

    # -- epochs ------------------------------------------------------------------------------
    def fixes(self, t_s) -> GpsEpochs:
        g = self.model
        t = np.atleast_1d(np.asarray(t_s, float))
        cell = np.clip(np.floor(t / GRID_S + 1e-9).astype(int), 0, self._u.shape[0] - 1)
        pdop, peak = self.pdop(t)
        hdop = g.hdop_fraction * pdop
        vdop = np.sqrt(pdop**2 - hdop**2)
        scale = np.stack([hdop / SQRT2, hdop / SQRT2, vdop], -1)
        err = scale * (g.uere_m * self._u[cell] + g.white_m * self._w[cell]) + self._jump(t)
        ant = self.world.antenna(t)
        rm, rn = earth.radii_m(ant.lat_rad)
        lat = ant.lat_rad + err[:, 0] / (rm + ant.h_m)
        lon = ant.lon_rad + err[:, 1] / ((rn + ant.h_m) * np.cos(ant.lat_rad))
        h = ant.h_m - err[:, 2]
        vel = ant.vel_ned_mps + g.velocity_uere_mps * scale * self._wv[cell]
        n_sats = np.clip(np.rint(4 + 15 / pdop**2), 4, 12).astype(int)
        out = self.in_outage(t)
        fix = ~out
        nan = np.where(fix, 1.0, np.nan)
        return GpsEpochs(
            t_s=t, has_fix=fix, lat_deg=np.degrees(lat) * nan, lon_deg=np.degrees(lon) * nan,
            h_m=h * nan, vel_ned_mps=vel * nan[:, None],
            pdop=np.round(pdop, 1) * nan, hdop=np.round(hdop, 1) * nan,
            vdop=np.round(vdop, 1) * nan, n_sats=np.where(fix, n_sats, 3),
            true_lat_deg=np.degrees(ant.lat_rad), true_lon_deg=np.degrees(ant.lon_rad),
            true_h_m=ant.h_m, true_vel_ned_mps=ant.vel_ned_mps,
            error_ned_m=err * nan[:, None], in_spike=peak & fix)

    def epoch_times(self, t0_s: float = 0.0, t1_s: float | None = None) -> np.ndarray:
        """The receiver's output instants on the world clock (receiver time = host + offset,
        epochs on whole multiples of the period in receiver time)."""
        g = self.model
        t1 = self.world.duration_s if t1_s is None else t1_s
        period = 1.0 / g.rate_hz
        k0 = math.ceil((t0_s + g.clock_offset_s) / period - 1e-9)
        k1 = math.floor((t1 + g.clock_offset_s) / period + 1e-9)
        return np.arange(k0, k1 + 1) * period - g.clock_offset_s

    def fix_at(self, t_s: float) -> GpsFixTruth:
        e = self.fixes(np.array([float(t_s)]))
        v = tuple(float(x) for x in e.vel_ned_mps[0])
        return GpsFixTruth(
            t_s=float(t_s), has_fix=bool(e.has_fix[0]), lat_deg=float(e.lat_deg[0]),
            lon_deg=float(e.lon_deg[0]), h_m=float(e.h_m[0]), vel_ned_mps=v,
            pdop=float(e.pdop[0]), hdop=float(e.hdop[0]), vdop=float(e.vdop[0]),
            n_sats=int(e.n_sats[0]), solution_type=0, true_lat_deg=float(e.true_lat_deg[0]),
            true_lon_deg=float(e.true_lon_deg[0]), true_h_m=float(e.true_h_m[0]),
            true_vel_ned_mps=tuple(float(x) for x in e.true_vel_ned_mps[0]))

