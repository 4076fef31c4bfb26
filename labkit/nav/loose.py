"""The field navigator: FieldData in, NavResult out (loosely coupled IMU/GPS, thesis 4.4).

`navigate(data, options)` aligns (labkit.nav.alignment), runs the compiled filter
(labkit.nav.loose_kernels) from the end of the static period to the last IMU sample, and
summarises (labkit.nav.loose_stats). Degrees at this edge, SI inside.

Noise model: the IMU's white noise densities are the data sheet's (ARW 4.5 deg/sqrt(h), VRW
1 m/s/sqrt(h)); a polled record carries the native stream's noise in every sample, so the
densities the filter assumes grow by sqrt(native rate / poll rate) (x2.58 at 20 Hz of 133 Hz).
Bias instability: a first-order Markov bias of sigma and correlation time, carried as a random
walk of PSD 2 sigma^2 / tau. The receiver: correlated position error uere x DOP (tau), white
white_m x DOP, velocity velocity_uere x DOP.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from labkit.core.errors import ConfigError, LabkitError
from labkit.nav import loose_kernels as lk
from labkit.nav.alignment import initial_state
from labkit.nav.field import FieldData


@dataclass
class NavOptions:
    pdop_max: float = 5.0                 # gate fixes' position above this PDOP (inf: case 1)
    gate_velocity: bool = False           # also drop their velocity
    initial_attitude_deg: tuple | None = None      # (roll, pitch, yaw); None: level + GPS course
    initial_attitude_sigma_deg: tuple = (0.5, 0.5, 2.0)
    calibration: dict | None = None       # CalibResult JSON (labkit calibrate --json)
    static_period_s: tuple | None = None  # overrides the data's / the detected one
    accel_bias_sigma0_mps2: float = 0.06  # data-sheet prior without a calibration
    gyro_drift_sigma0_dps: float = 0.5
    repeatability_accel_mps2: float = 0.008   # turn-on to turn-on (thesis: within 15 %)
    repeatability_gyro_dps: float = 0.035     # (thesis: within 10 %)
    heading_mount_sigma_deg: float = 1.0  # IMU x axis against the car's course
    arw_dps_rthz: float = 4.5 / 60.0
    vrw_mps_rthz: float = 1.0 / 60.0
    gyro_bias_instability_dps: float = 0.01
    accel_bias_instability_mps2: float = 5e-4
    bias_correlation_time_s: float = 100.0
    gps_uere_m: float = 1.6
    gps_tau_s: float = 30.0
    gps_white_m: float = 0.3
    gps_velocity_uere_mps: float = 0.03
    kappa: float = 0.0
    history_rate_hz: float = 10.0
    segments_s: list | None = None        # [(t0, t1), ...] for the segment table; None: auto

    def validate(self) -> None:
        def bad(name, msg):
            raise ConfigError("navigate options", None, name, msg)

        if not self.pdop_max > 0:
            bad("pdop_max", f"must be > 0 (inf for no gating), got {self.pdop_max!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and f.name != "pdop_max" and not (math.isfinite(v) and v >= 0):
                bad(f.name, f"must be a finite number >= 0, got {v!r}")
        for name in ("gps_tau_s", "bias_correlation_time_s", "history_rate_hz"):
            if not getattr(self, name) > 0:
                bad(name, "must be > 0")
        for name in ("initial_attitude_deg", "initial_attitude_sigma_deg"):
            v = getattr(self, name)
            if v is not None and (len(v) != 3 or not all(math.isfinite(a) for a in v)):
                bad(name, "needs three finite numbers (roll, pitch, yaw)")
        if not 15 + self.kappa > 0:
            bad("kappa", "15 + kappa must be > 0")

    def noise_psd(self, data: FieldData):
        """(q_accel, q_gyro, q_accel_bias, q_gyro_bias) SI, with the polled-rate scaling."""
        k = 1.0
        if data.imu.polled and data.imu.nominal_rate_hz < data.imu.native_rate_hz:
            k = math.sqrt(data.imu.native_rate_hz / data.imu.nominal_rate_hz)
        tau = self.bias_correlation_time_s
        return (np.array([(self.vrw_mps_rthz * k) ** 2, math.radians(self.arw_dps_rthz * k) ** 2,
                          2 * self.accel_bias_instability_mps2**2 / tau,
                          2 * math.radians(self.gyro_bias_instability_dps) ** 2 / tau]), k)


@dataclass
class NavResult:
    """Per-row trajectory (history rows), per-GPS-epoch residuals, outages, segments, NEES.

    trajectory: t_s, lat_deg, lon_deg, h_m, vel_ned_mps (n, 3), roll/pitch/yaw_deg, sigma_ned_m
      (n, 3), cov_ne_m2 (n,), pos_cov_m2 (n, 6: NN NE ND EE ED DD), sigma_vel_mps (n, 3),
      sigma_att_deg (n, 3), accel_bias_mps2, gyro_drift_dps (n, 3), gps_error_m (n, 3: the
      receiver-error estimate s u is not kept per row; u is, unitless).
    epochs: t_s, has_fix, pdop, used_pos, used_vel, innovation (m, 6: N E D m, V_N V_E V_D m/s),
      innovation_sigma (m, 6), residual (m, 6: fix minus fused antenna), nis (m,).
    """

    trajectory: dict
    epochs: dict
    outages: list
    segments: list
    summary: dict
    options: dict
    truth_eval: dict | None = None
    meta: dict = field(default_factory=dict)


_FAIL = {lk.FAIL_PREDICT: "covariance lost positive definiteness before a prediction",
         lk.FAIL_UPDATE: "innovation covariance not positive definite",
         lk.FAIL_NONFINITE: "state or covariance became non-finite"}


def gps_arrays(data: FieldData, options: NavOptions):
    """Fixes in the filter's units: positions (rad, rad, m), scales, variances and gates."""
    g = data.gps
    fix = np.asarray(g.has_fix, bool)
    hd = np.where(fix, g.hdop, 1.0)
    vd = np.where(fix, g.vdop, 1.0)
    dop = np.stack([hd / math.sqrt(2), hd / math.sqrt(2), vd], -1)
    z_pos = np.where(fix[:, None], np.column_stack([np.radians(g.lat_deg), np.radians(g.lon_deg),
                                                    g.h_m]), 0.0)
    z_vel = np.where(fix[:, None], g.vel_ned_mps, 0.0)
    rdiag = np.column_stack([(options.gps_white_m * dop) ** 2,
                             (options.gps_velocity_uere_mps * dop) ** 2])
    # the predicted antenna velocity uses one gyro sample: its white noise times the lever
    # arm (isotropic share, 2/3 |r|^2 per axis) is measurement noise too
    q, _ = options.noise_psd(data)
    sigma_gyro2 = q[1] * data.imu.nominal_rate_hz
    rdiag[:, 3:] += sigma_gyro2 * (2.0 / 3.0) * float(np.dot(data.lever_arm_m, data.lever_arm_m))
    rdiag = np.maximum(rdiag, 1e-8)
    good = fix & (np.nan_to_num(g.pdop, nan=np.inf) <= options.pdop_max)
    use_vel = good if options.gate_velocity else fix
    return (np.ascontiguousarray(z_pos), np.ascontiguousarray(z_vel),
            np.ascontiguousarray(options.gps_uere_m * dop), np.ascontiguousarray(rdiag),
            good, use_vel, fix)


def navigate(data: FieldData, options: NavOptions | None = None) -> NavResult:
    from labkit.nav import loose_stats

    options = options or NavOptions()
    options.validate()
    data.check()
    q, k_polled = options.noise_psd(data)
    init = initial_state(data, options, q)
    imu = data.imu
    s = init.index
    t = np.ascontiguousarray(imu.t_s[s:], float)
    gyro = np.ascontiguousarray(np.radians(imu.rate_dps[s:]))
    accel = np.ascontiguousarray(imu.accel_mps2[s:], float)
    z_pos, z_vel, scale, rdiag, use_pos, use_vel, fix = gps_arrays(data, options)
    dt = float(np.median(np.diff(t)))
    every = max(1, int(round(1.0 / (options.history_rate_hz * dt))))
    out = lk.run_loose(t, gyro, accel, np.ascontiguousarray(data.gps.t_s, float), z_pos, z_vel,
                       scale, rdiag, use_pos, use_vel, fix, init.x, np.zeros(3), init.P,
                       float(options.kappa), q, float(options.gps_tau_s),
                       np.asarray(data.lever_arm_m, float), every)
    status, index = out[0], out[1]
    if status != lk.OK:
        raise LabkitError(f"navigate: filter stopped at IMU sample {s + index} "
                          f"(t = {t[index]:.3f} s): {_FAIL[status]}")
    result = loose_stats.build_result(data, options, init, out, use_pos, use_vel, fix, k_polled)
    return result
