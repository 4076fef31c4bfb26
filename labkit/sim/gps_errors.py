"""Stand-alone GPS receiver errors for a vehicle world: what the fixes report at each epoch.

Two receivers, chosen by the scenario's `gps.model`; both report DOPs rounded to 0.1 and share
the outages (no fix: position, velocity and DOPs NaN, 3 satellites) and the PDOP spikes (PDOP
raised to the spike's value with half-cosine ramps of ramp_s; while at its peak the fix is off
by the spike's jump, so a PDOP gate removes the jump whole). Per N, E, D the errors scale with
s(t) = (HDOP/sqrt2, HDOP/sqrt2, VDOP) (so HDOP^2 = s_N^2 + s_E^2).

`gauss-markov` (GaussMarkovGps, labkit's first model; the navigator's own assumptions):
  PDOP(t)  = pdop_nominal + pdop_wander sin(2 pi t / wander_period + phase);
  HDOP     = hdop_fraction PDOP, VDOP = sqrt(PDOP^2 - HDOP^2);
  position = uere s u(t) + white s w + jump,  u: unit first-order Gauss-Markov per axis with
             correlation time tau_s, w: unit white;
  velocity = velocity_uere s w_v (Doppler: white, centimetres per second);
  satellites n = clip(round(4 + 15 / PDOP^2), 4, 12).

`constellation` (ConstellationGps: a different receiver, to test the navigator on data whose
assumptions are not its own):
  satellites n(t): a bounded random walk of +-1 at Poisson instants (mean change_mean_s);
  HDOP     = hdop_k / sqrt(n - 3) g, g a lognormal geometry factor drawn per satellite set;
             PDOP = HDOP / f, f drawn per set in hdop_fraction_range; VDOP from both;
  position = s (slow_m a(t) + fast_m b(t) + white_m w) + jump, a and b unit Gauss-Markov of
             slow_tau_s and fast_tau_s; at each change of the satellite set a keeps only
             change_keep of its value (a <- k a + sqrt(1 - k^2) n: a jump of the solution);
  velocity = s (velocity_mps c(t) + velocity_white_mps w_v), c unit Gauss-Markov of
             velocity_tau_s (a receiver's velocity filter: correlated, not white).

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
    true_hdop: np.ndarray | None = None   # the DOPs the errors were scaled with (not rounded)
    true_vdop: np.ndarray | None = None


def unit_gauss_markov(rng: np.random.Generator, n: int, tau_s: float, dt_s: float = GRID_S,
                      axes: int = 3) -> np.ndarray:
    """(n, axes) unit first-order Gauss-Markov samples dt_s apart, started stationary:
    u_k = phi u_(k-1) + sqrt(1 - phi^2) n_k, phi = exp(-dt / tau)."""
    phi = math.exp(-dt_s / tau_s)
    drive = rng.standard_normal((n, axes))
    drive[0] /= math.sqrt(1.0 - phi * phi)
    return lfilter([math.sqrt(1.0 - phi * phi)], [1.0, -phi], drive, axis=0)


def _sats_for(pdop):
    """Satellites a PDOP suggests: clip(round(4 + 15 / PDOP^2), 4, 12), 8 at 1.9, 4 at >= 5."""
    return np.clip(np.rint(4 + 15 / np.asarray(pdop) ** 2), 4, 12).astype(int)


class _Receiver:
    """What both receivers share: the grid, outages, spikes and jumps, epochs, fix_at.
    Implements labkit.sim.gps_truth.GpsTruthSource."""

    def __init__(self, world, seed: int | np.random.SeedSequence | None = None):
        self.world = world
        self.model = g = world.scenario.gps
        seq = (seed if isinstance(seed, np.random.SeedSequence)
               else np.random.SeedSequence(world.scenario.seed if seed is None else seed))
        self._n = int(math.ceil((world.duration_s + MARGIN_S) / GRID_S)) + 1
        self._jump_seed = None
        self._draw(seq)                       # sets _jump_seed among its draws
        rng = np.random.default_rng(self._jump_seed)
        self._jumps = []
        for sp in g.pdop_spikes:
            az = rng.uniform(0, 2 * math.pi)
            if sp.jump_azimuth_deg is not None:
                az = math.radians(sp.jump_azimuth_deg)
            self._jumps.append(np.array([sp.jump_m * math.cos(az), sp.jump_m * math.sin(az),
                                         sp.jump_down_m]))

    def _cell(self, t):
        return np.clip(np.floor(t / GRID_S + 1e-9).astype(int), 0, self._n - 1)

    # -- to be given by each receiver ---------------------------------------------------------
    def _draw(self, seq: np.random.SeedSequence) -> None:
        raise NotImplementedError

    def _base_dops(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(PDOP, HDOP / PDOP, satellites) outside the spikes (inside them the satellites
        are at most what the raised PDOP leaves: 4 + 15 / PDOP^2)."""
        raise NotImplementedError

    def _errors(self, t, cell, scale) -> tuple[np.ndarray, np.ndarray]:
        """(position error (N, 3) m, velocity error (N, 3) m/s) before the spikes' jumps."""
        raise NotImplementedError

    # -- deterministic parts -----------------------------------------------------------------
    def dops(self, t_s):
        """(PDOP, HDOP, VDOP, satellites, spike peak mask), continuous (NaN-free; outages are
        applied by `fixes`)."""
        t = np.asarray(t_s, float)
        p, frac, sats = self._base_dops(t)
        peak = np.zeros(t.shape, bool)
        window = np.zeros(t.shape, bool)
        for sp in self.model.pdop_spikes:
            if sp.ramp_s > 0:
                up = np.clip((t - sp.start_s) / sp.ramp_s, 0, 1)
                down = np.clip((sp.end_s - t) / sp.ramp_s, 0, 1)
                w = 0.5 * (1 - np.cos(np.pi * np.minimum(up, down)))
            else:
                w = ((t >= sp.start_s) & (t < sp.end_s)).astype(float)
            inside = (t >= sp.start_s) & (t < sp.end_s)
            window |= inside
            w = np.where(inside, w, 0.0)
            p = np.maximum(p, p + (sp.pdop - p) * w)
            peak |= w >= 1.0
        hdop = frac * p
        sats = np.where(window, np.minimum(sats, _sats_for(p)), sats)
        return p, hdop, np.sqrt(p**2 - hdop**2), sats, peak

    def pdop(self, t_s):
        """Continuous PDOP and the spike peak mask."""
        p, _, _, _, peak = self.dops(t_s)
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
        t = np.atleast_1d(np.asarray(t_s, float))
        cell = self._cell(t)
        pdop, hdop, vdop, n_sats, peak = self.dops(t)
        scale = np.stack([hdop / SQRT2, hdop / SQRT2, vdop], -1)
        err, verr = self._errors(t, cell, scale)
        err = err + self._jump(t)
        ant = self.world.antenna(t)
        rm, rn = earth.radii_m(ant.lat_rad)
        lat = ant.lat_rad + err[:, 0] / (rm + ant.h_m)
        lon = ant.lon_rad + err[:, 1] / ((rn + ant.h_m) * np.cos(ant.lat_rad))
        h = ant.h_m - err[:, 2]
        vel = ant.vel_ned_mps + verr
        fix = ~self.in_outage(t)
        nan = np.where(fix, 1.0, np.nan)
        return GpsEpochs(
            t_s=t, has_fix=fix, lat_deg=np.degrees(lat) * nan, lon_deg=np.degrees(lon) * nan,
            h_m=h * nan, vel_ned_mps=vel * nan[:, None],
            pdop=np.round(pdop, 1) * nan, hdop=np.round(hdop, 1) * nan,
            vdop=np.round(vdop, 1) * nan, n_sats=np.where(fix, n_sats, 3),
            true_lat_deg=np.degrees(ant.lat_rad), true_lon_deg=np.degrees(ant.lon_rad),
            true_h_m=ant.h_m, true_vel_ned_mps=ant.vel_ned_mps,
            error_ned_m=err * nan[:, None], in_spike=peak & fix, true_hdop=hdop * nan,
            true_vdop=vdop * nan)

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


class GaussMarkovGps(_Receiver):
    """One first-order Gauss-Markov error per axis, DOPs on a slow sinusoid."""

    def _draw(self, seq):
        g = self.model
        s_gm, s_white, s_vel, s_jump, s_phase = seq.spawn(5)
        self._jump_seed = s_jump
        self._u = unit_gauss_markov(np.random.default_rng(s_gm), self._n, g.tau_s)
        self._w = np.random.default_rng(s_white).standard_normal((self._n, 3))
        self._wv = np.random.default_rng(s_vel).standard_normal((self._n, 3))
        self._phase = float(np.random.default_rng(s_phase).uniform(0, 2 * math.pi))

    def _base_dops(self, t):
        g = self.model
        p = g.pdop_nominal + g.pdop_wander * np.sin(2 * np.pi * t / g.wander_period_s
                                                    + self._phase)
        return p, np.full(t.shape, g.hdop_fraction), _sats_for(p)

    def _errors(self, t, cell, scale):
        g = self.model
        err = scale * (g.uere_m * self._u[cell] + g.white_m * self._w[cell])
        return err, g.velocity_uere_mps * scale * self._wv[cell]


class ConstellationGps(_Receiver):
    """Satellites that rise and set, errors on three time scales, correlated Doppler."""

    def _draw(self, seq):
        c = self.model.constellation
        s_sets, s_geo, s_slow, s_fast, s_white, s_vel, s_vw, s_jump = seq.spawn(8)
        n = self._n
        rng = np.random.default_rng(s_sets)
        # changes of the satellite set: Poisson instants on the grid, +-1 satellite each
        change = rng.random(n) < GRID_S / c.change_mean_s
        change[0] = False
        step = np.where(rng.random(n) < 0.5, -1, 1)
        sats = np.full(n, c.sats_start)
        k = c.sats_start
        for i in np.flatnonzero(change):         # a bounded walk: a few dozen changes a drive
            k = min(max(k + int(step[i]), c.sats_min), c.sats_max)
            sats[i:] = k
        set_id = np.cumsum(change)
        rg = np.random.default_rng(s_geo)
        geo = np.exp(c.geometry_sigma * rg.standard_normal(set_id[-1] + 1))
        lo, hi = c.hdop_fraction_range
        frac = rg.uniform(lo, hi, set_id[-1] + 1)
        self._sats = sats
        self._hdop = c.hdop_k / np.sqrt(np.maximum(sats - 3, 1)) * geo[set_id]
        self._frac = frac[set_id]
        # the slow error keeps only change_keep of itself across a change of the set
        phi = math.exp(-GRID_S / c.slow_tau_s)
        a = np.random.default_rng(s_slow).standard_normal((n, 3))
        gain = np.where(change, math.sqrt(1.0 - c.change_keep**2), math.sqrt(1.0 - phi * phi))
        keep = np.where(change, c.change_keep, phi)
        slow = np.empty((n, 3))
        slow[0] = a[0]
        for i in range(1, n):                    # a varying recursion: ~10^4 steps a drive
            slow[i] = keep[i] * slow[i - 1] + gain[i] * a[i]
        self._slow = slow
        self._fast = unit_gauss_markov(np.random.default_rng(s_fast), n, c.fast_tau_s)
        self._w = np.random.default_rng(s_white).standard_normal((n, 3))
        self._v = unit_gauss_markov(np.random.default_rng(s_vel), n, c.velocity_tau_s)
        self._wv = np.random.default_rng(s_vw).standard_normal((n, 3))
        self._jump_seed = s_jump

    def _base_dops(self, t):
        cell = self._cell(t)
        hdop = self._hdop[cell]
        frac = self._frac[cell]
        return hdop / frac, frac, self._sats[cell]

    def _errors(self, t, cell, scale):
        c = self.model.constellation
        err = scale * (c.slow_m * self._slow[cell] + c.fast_m * self._fast[cell]
                       + c.white_m * self._w[cell])
        verr = scale * (c.velocity_mps * self._v[cell] + c.velocity_white_mps * self._wv[cell])
        return err, verr


RECEIVERS = {"gauss-markov": GaussMarkovGps, "constellation": ConstellationGps}


def ScenarioGps(world, seed: int | np.random.SeedSequence | None = None) -> _Receiver:  # noqa: N802
    """The receiver the world's scenario names (`gps.model`), errors drawn from seed."""
    return RECEIVERS[world.scenario.gps.model](world, seed)
