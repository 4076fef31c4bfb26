"""Sensor error model of the simulated IMU400CD: what lies between the true inputs and the packet.

Per triad (gyro in deg/s, accelerometer in m/s^2), sample k at internal rate f_s:

    x  = M (true input)                               misalignment / non-orthogonality
    y  = (1 + s) x + k2 x^2                           scale factor error, quadratic non-linearity
       + b + b_w exp(-(t - t_on)/tau_w) + g_k + w_k   turn-on bias, warm-up, Gauss-Markov, white
    y  <- first-order low-pass (output bandwidth)
    y  <- round(y / resolution) * resolution, clipped to the range

Defaults: data sheet = thesis table 2.1 (IMU-CD400-200); nominal biases = thesis table 4.4 (estimated
on the real unit); terms the data sheet does not give are labkit assumptions, marked as such.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from labkit.sim.recursion import first_order

from labkit.core.errors import LabkitError

DEG_RTHR_TO_DEG_RTS = 1.0 / 60.0   # deg/sqrt(h) -> deg/sqrt(s)


def _off_diagonal(m6) -> np.ndarray:
    """(xy, xz, yx, yz, zx, zy) small angles in rad -> I + off-diagonal matrix."""
    xy, xz, yx, yz, zx, zy = m6
    return np.array([[1.0, xy, xz], [yx, 1.0, yz], [zx, zy, 1.0]])


@dataclass(frozen=True)
class ImuErrorModel:
    # Nominal biases: thesis table 4.4 (values estimated on the real unit).
    bias_accel_mps2: tuple = (-0.013, 0.055, -0.011)
    bias_gyro_dps: tuple = (0.17, 0.14, 0.35)
    # Turn-on spread, drawn per power-up / mounting around the nominal (1 sigma per axis). labkit
    # assumption sized from the thesis' repeatability over three mountings (accel within 15 %,
    # gyro within 10 % of the mean).
    turn_on_sigma_accel_mps2: float = 0.002
    turn_on_sigma_gyro_dps: float = 0.01
    # Scale-factor errors, fraction (data sheet: < 1 %); fixed per unit.
    scale_factor_accel: tuple = (0.002, -0.003, 0.0025)
    scale_factor_gyro: tuple = (0.004, -0.003, 0.005)
    # Quadratic non-linearity: deviation at full range as a fraction of the range
    # (data sheet bounds: < 1 % FS accel, < 0.3 % FS gyro).
    nonlinearity_accel_fs: float = 0.01
    nonlinearity_gyro_fs: float = 0.003
    # Axis misalignment, rad, (xy, xz, yx, yz, zx, zy). Scaled mode is factory-corrected; the
    # residual 0.3-0.5 mrad is a labkit assumption.
    misalignment_accel_rad: tuple = (3e-4, -4e-4, 2e-4, 5e-4, -3e-4, 4e-4)
    misalignment_gyro_rad: tuple = (-4e-4, 3e-4, 5e-4, -2e-4, 4e-4, -3e-4)
    # White noise: angle random walk, deg/sqrt(h) (data sheet < 4.5), velocity random walk,
    # m/s/sqrt(h) (data sheet < 1). Per-sample sigma = RW * sqrt(f_s).
    arw_deg_rthr: float = 4.5
    vrw_mps_rthr: float = 1.0
    # Bias instability: first-order Gauss-Markov, stationary sigma and correlation time
    # (not in the data sheet: labkit assumption).
    bias_instability_gyro_dps: float = 0.01
    bias_instability_accel_mps2: float = 5e-4
    bias_corr_time_s: float = 100.0
    # Output resolution (data sheet: < 0.05 deg/s, < 0.6 mg); 0 disables.
    resolution_gyro_dps: float = 0.05
    resolution_accel_mg: float = 0.6
    # Output bandwidth, first-order low-pass corner, Hz (data sheet: > 25 Hz gyro, > 75 Hz accel);
    # None disables.
    bandwidth_gyro_hz: float | None = 25.0
    bandwidth_accel_hz: float | None = 75.0
    # Warm-up after power-on (data sheet: valid < 1 s, 30 s warm-up recommended): temperature rises
    # by temp_rise_c and a bias term decays, both with warmup_tau_s (labkit assumption).
    warmup_tau_s: float = 10.0
    temp_ambient_c: float = 25.0
    temp_rise_c: float = 6.0
    temp_noise_c: float = 0.05
    warmup_bias_gyro_dps: tuple = (0.05, -0.04, 0.06)
    warmup_bias_accel_mps2: tuple = (0.003, -0.002, 0.004)

    @classmethod
    def ideal(cls) -> "ImuErrorModel":
        """A perfect sensor: no bias, noise, filtering or quantisation beyond the packet's count."""
        z3 = (0.0, 0.0, 0.0)
        return cls(bias_accel_mps2=z3, bias_gyro_dps=z3, turn_on_sigma_accel_mps2=0.0,
                   turn_on_sigma_gyro_dps=0.0, scale_factor_accel=z3, scale_factor_gyro=z3,
                   nonlinearity_accel_fs=0.0, nonlinearity_gyro_fs=0.0,
                   misalignment_accel_rad=(0.0,) * 6, misalignment_gyro_rad=(0.0,) * 6,
                   arw_deg_rthr=0.0, vrw_mps_rthr=0.0, bias_instability_gyro_dps=0.0,
                   bias_instability_accel_mps2=0.0, resolution_gyro_dps=0.0,
                   resolution_accel_mg=0.0, bandwidth_gyro_hz=None, bandwidth_accel_hz=None,
                   temp_rise_c=0.0, temp_noise_c=0.0, warmup_bias_gyro_dps=z3,
                   warmup_bias_accel_mps2=z3)

    @classmethod
    def white_only(cls, **overrides) -> "ImuErrorModel":
        """Turn-on bias (nominal + spread) and white noise (ARW, VRW) only."""
        base = cls()
        return replace(cls.ideal(), bias_accel_mps2=base.bias_accel_mps2,
                       bias_gyro_dps=base.bias_gyro_dps,
                       turn_on_sigma_accel_mps2=base.turn_on_sigma_accel_mps2,
                       turn_on_sigma_gyro_dps=base.turn_on_sigma_gyro_dps,
                       arw_deg_rthr=base.arw_deg_rthr, vrw_mps_rthr=base.vrw_mps_rthr, **overrides)

    @classmethod
    def from_mapping(cls, values: dict, base: "ImuErrorModel | None" = None) -> "ImuErrorModel":
        """A scenario's error model: the default (or `base`) with the given fields replaced.

        Unknown names, wrong lengths, non-finite numbers and negative noise figures raise
        LabkitError naming the field."""
        base = cls() if base is None else base
        known = {f.name: getattr(base, f.name) for f in fields(cls)}
        out = {}
        for name, value in dict(values).items():
            if name not in known:
                raise LabkitError(f"ImuErrorModel: unknown field {name!r}")
            default = known[name]
            if isinstance(default, tuple):
                arr = np.asarray(value, float).ravel()
                if arr.size != len(default):
                    raise LabkitError(f"ImuErrorModel.{name}: needs {len(default)} numbers, "
                                      f"got {arr.size}")
                value = tuple(float(v) for v in arr)
                nums = value
            elif value is None:
                if default is not None and name not in _OPTIONAL:
                    raise LabkitError(f"ImuErrorModel.{name}: a number is required")
                nums = ()
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                    raise LabkitError(f"ImuErrorModel.{name}: expected a number, got {value!r}")
                value = float(value)
                nums = (value,)
                if name in _NON_NEGATIVE and value < 0:
                    raise LabkitError(f"ImuErrorModel.{name}: must be >= 0, got {value!r}")
            if not all(math.isfinite(v) for v in nums):
                raise LabkitError(f"ImuErrorModel.{name}: must be finite")
            out[name] = value
        return replace(base, **out)

    def draw_turn_on(self, rng: np.random.Generator) -> "ImuTurnOn":
        """The realisation of one power-up: what a calibration should find."""
        gm_g = rng.normal(0.0, 1.0, 3) * self.bias_instability_gyro_dps
        gm_a = rng.normal(0.0, 1.0, 3) * self.bias_instability_accel_mps2
        return ImuTurnOn(
            bias_accel_mps2=np.asarray(self.bias_accel_mps2, float)
            + rng.normal(0.0, 1.0, 3) * self.turn_on_sigma_accel_mps2,
            bias_gyro_dps=np.asarray(self.bias_gyro_dps, float)
            + rng.normal(0.0, 1.0, 3) * self.turn_on_sigma_gyro_dps,
            scale_factor_accel=np.asarray(self.scale_factor_accel, float),
            scale_factor_gyro=np.asarray(self.scale_factor_gyro, float),
            misalignment_accel=_off_diagonal(self.misalignment_accel_rad),
            misalignment_gyro=_off_diagonal(self.misalignment_gyro_rad),
            warmup_bias_accel_mps2=np.asarray(self.warmup_bias_accel_mps2, float),
            warmup_bias_gyro_dps=np.asarray(self.warmup_bias_gyro_dps, float),
            gm_accel0_mps2=gm_a, gm_gyro0_dps=gm_g)


_OPTIONAL = ("bandwidth_gyro_hz", "bandwidth_accel_hz")
_NON_NEGATIVE = ("turn_on_sigma_accel_mps2", "turn_on_sigma_gyro_dps", "arw_deg_rthr",
                 "vrw_mps_rthr", "bias_instability_gyro_dps", "bias_instability_accel_mps2",
                 "bias_corr_time_s", "resolution_gyro_dps", "resolution_accel_mg",
                 "warmup_tau_s", "temp_noise_c", "bandwidth_gyro_hz", "bandwidth_accel_hz")


@dataclass
class ImuTurnOn:
    """Realised constants of one power-up (the truth tests compare against)."""

    bias_accel_mps2: np.ndarray      # nominal + turn-on draw, the settled bias
    bias_gyro_dps: np.ndarray
    scale_factor_accel: np.ndarray
    scale_factor_gyro: np.ndarray
    misalignment_accel: np.ndarray   # 3x3, applied as M @ x
    misalignment_gyro: np.ndarray
    warmup_bias_accel_mps2: np.ndarray
    warmup_bias_gyro_dps: np.ndarray
    gm_accel0_mps2: np.ndarray       # Gauss-Markov state at power-on
    gm_gyro0_dps: np.ndarray

    def to_truth_dict(self) -> dict:
        """The realised constants as plain lists (matrices as nested lists, applied M @ x)."""
        return {f.name: np.asarray(getattr(self, f.name), float).tolist() for f in fields(self)}


class _Triad:
    """Stateful per-triad chain (low-pass and Gauss-Markov carry over between batches)."""

    def __init__(self, rate_hz, sf, misalign, k2, bias, warm_bias, gm0, gm_sigma, tau_gm,
                 white_sigma, bw_hz, resolution, full_range):
        dt = 1.0 / rate_hz
        self.m, self.sf, self.k2 = misalign, sf, k2
        self.bias, self.warm = bias, warm_bias
        self.gm = gm0.copy()
        self.phi = np.exp(-dt / tau_gm)                    # x_k = phi x_(k-1) + q n_k
        self.q = gm_sigma * np.sqrt(1.0 - self.phi ** 2)
        self.white = white_sigma
        self.alpha = None if bw_hz is None else 1.0 - np.exp(-2.0 * np.pi * bw_hz * dt)
        self.lp = None
        self.res, self.range = resolution, full_range

    def apply(self, x_true, warm_factor, rng_gm, rng_white):
        n = len(x_true)
        x = x_true @ self.m.T
        y = (1.0 + self.sf) * x + self.k2 * x ** 2 + self.bias + warm_factor[:, None] * self.warm
        if self.q > 0:
            g = first_order(self.q, self.phi, rng_gm.standard_normal((n, 3)), self.gm)
            self.gm = g[-1].copy()
            y = y + g
        if self.white > 0:
            y = y + self.white * rng_white.standard_normal((n, 3))
        if self.alpha is not None:
            a = self.alpha
            if self.lp is None:
                self.lp = y[0].copy()                     # start settled, not from zero
            y = first_order(a, 1.0 - a, y, self.lp)
            self.lp = y[-1].copy()
        if self.res > 0:
            y = np.rint(y / self.res) * self.res
        return np.clip(y, -self.range, self.range)


class SensorProcess:
    """Applies an error model to true inputs sampled at the unit's internal rate, batch by batch.

    Each noise source draws from its own generator, so sample k's noise depends on the seed and k
    only, not on how the samples were split into batches."""

    def __init__(self, model: ImuErrorModel, turn_on: ImuTurnOn, rate_hz: float, t_on_s: float,
                 seed, rate_range_dps: float = 200.0, g_range: float = 4.0, g_mps2: float = 9.80):
        self.model, self.turn_on, self.t_on_s = model, turn_on, t_on_s
        seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(s) for s in seq.spawn(5)]
        tau = model.bias_corr_time_s
        self.gyro = _Triad(rate_hz, turn_on.scale_factor_gyro, turn_on.misalignment_gyro,
                           model.nonlinearity_gyro_fs / rate_range_dps, turn_on.bias_gyro_dps,
                           turn_on.warmup_bias_gyro_dps, turn_on.gm_gyro0_dps,
                           model.bias_instability_gyro_dps, tau,
                           model.arw_deg_rthr * DEG_RTHR_TO_DEG_RTS * np.sqrt(rate_hz),
                           model.bandwidth_gyro_hz, model.resolution_gyro_dps, rate_range_dps)
        a_range = g_range * g_mps2
        self.accel = _Triad(rate_hz, turn_on.scale_factor_accel, turn_on.misalignment_accel,
                            model.nonlinearity_accel_fs / a_range, turn_on.bias_accel_mps2,
                            turn_on.warmup_bias_accel_mps2, turn_on.gm_accel0_mps2,
                            model.bias_instability_accel_mps2, tau,
                            model.vrw_mps_rthr / 60.0 * np.sqrt(rate_hz),
                            model.bandwidth_accel_hz, model.resolution_accel_mg * 1e-3 * g_mps2,
                            a_range)

    def to_truth_dict(self) -> dict:
        """Everything a calibration could be scored against: the power-up constants, the
        quadratic coefficients as applied (y += k2 (M x)^2, per deg/s and per m/s^2), and the
        noise figures (densities per sqrt(Hz), Gauss-Markov sigma and correlation time)."""
        m = self.model
        d = self.turn_on.to_truth_dict()
        d.update(quadratic_gyro_per_dps=[float(self.gyro.k2)] * 3,
                 quadratic_accel_per_mps2=[float(self.accel.k2)] * 3,
                 arw_dps_rthz=m.arw_deg_rthr * DEG_RTHR_TO_DEG_RTS,
                 vrw_mps_rthz=m.vrw_mps_rthr / 60.0,
                 bias_instability_gyro_dps=m.bias_instability_gyro_dps,
                 bias_instability_accel_mps2=m.bias_instability_accel_mps2,
                 bias_corr_time_s=m.bias_corr_time_s,
                 rate_range_dps=float(self.gyro.range), accel_range_mps2=float(self.accel.range))
        return d

    def warm_factor(self, t_s) -> np.ndarray:
        """exp(-(t - t_on)/tau): 1 at power-on, 0 once warm."""
        m = self.model
        if not m.warmup_tau_s > 0:
            return np.zeros_like(t_s)
        return np.exp(-np.maximum(t_s - self.t_on_s, 0.0) / m.warmup_tau_s)

    def temperature_c(self, t_s) -> np.ndarray:
        m = self.model
        warm = 1.0 - self.warm_factor(t_s)
        noise = m.temp_noise_c * self._rngs[4].standard_normal(len(t_s)) if m.temp_noise_c > 0 else 0.0
        return m.temp_ambient_c + m.temp_rise_c * warm + noise

    def step(self, t_s, omega_dps, f_mps2):
        """True inputs at t_s (N,), (N, 3), (N, 3) -> measured (rate_dps, accel_mps2, temp_c)."""
        t = np.asarray(t_s, float)
        wf = self.warm_factor(t)
        g_gm, g_w, a_gm, a_w, _ = self._rngs
        return (self.gyro.apply(np.asarray(omega_dps, float), wf, g_gm, g_w),
                self.accel.apply(np.asarray(f_mps2, float), wf, a_gm, a_w),
                self.temperature_c(t))


def constant_offsets(model: ImuErrorModel, turn_on: ImuTurnOn, omega_dps, f_mps2,
                     rate_range_dps: float = 200.0, g_range: float = 4.0, g_mps2: float = 9.80):
    """What a constant-bias calibration should find for constant true inputs (N=1 or (3,)).

    y - x = ((1 + s) M - I) x + k2 (M x)^2 + b: in one orientation a scale factor, a misalignment
    or a non-linearity is indistinguishable from a bias, so the filter's truth is this sum, not b
    alone. Warm-up transient and in-run wander are left out (they are not constant)."""
    def one(x, m, sf, k2, b):
        mx = m @ np.asarray(x, float)
        return (1.0 + sf) * mx + k2 * mx ** 2 + b - np.asarray(x, float)

    gyro = one(omega_dps, turn_on.misalignment_gyro, turn_on.scale_factor_gyro,
               model.nonlinearity_gyro_fs / rate_range_dps, turn_on.bias_gyro_dps)
    accel = one(f_mps2, turn_on.misalignment_accel, turn_on.scale_factor_accel,
                model.nonlinearity_accel_fs / (g_range * g_mps2), turn_on.bias_accel_mps2)
    return gyro, accel
