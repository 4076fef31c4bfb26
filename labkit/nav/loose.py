"""The field navigator: FieldData in, NavResult out (loosely coupled IMU/GPS, thesis 4.4).

`navigate(data, options)` aligns (labkit.nav.alignment), runs the compiled filter
(labkit.nav.loose_kernels) from the end of the static period to the last IMU sample, and
summarises (labkit.nav.loose_stats). Degrees at this edge, SI inside.

Noise model: the IMU's white noise densities are the data sheet's (ARW 4.5 deg/sqrt(h), VRW
1 m/s/sqrt(h)); a polled record carries the native stream's noise in every sample, so the
densities the filter assumes grow by sqrt(native rate / poll rate) (x2.58 at 20 Hz of 133 Hz).
Bias instability: a first-order Markov bias of sigma and correlation time, carried as a random
walk of PSD 2 sigma^2 / tau. The receiver, per axis and per unit of DOP: a correlated position
error (first-order Gauss-Markov, gps_uere_m, gps_tau_s) plus white gps_white_m; a velocity
error, white gps_velocity_uere_mps plus an optional correlated part (gps_velocity_correlated_mps,
gps_velocity_tau_s). Where an epoch lacks a DOP (an NMEA log without GSA) the model supplies
one (VDOP = vdop_per_hdop x HDOP, PDOP from both, dop_default when there is no DOP at all);
where it lacks a component (no vertical velocity in RMC/VTG, no height) that row is not used.
A GST sentence's position sigmas replace uere x DOP for that epoch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
from labkit.core.errors import ConfigError, LabkitError
from labkit.nav import loose_kernels as lk
from labkit.nav.alignment import initial_state
from labkit.nav.field import FieldData
from labkit.nav.gps_input import GpsInputs, gate_bounds, gps_arrays


@dataclass
class NavOptions:
    """Every model and choice of the navigator; defaults are the data sheets' (docs/navigation.md,
    "Models and their defaults"). A navigation config file sets any of them by name."""

    pdop_max: float = 5.0                 # gate fixes' position above this PDOP (inf: case 1)
    gate_velocity: bool = False           # also drop their velocity
    initial_attitude_deg: tuple | None = None      # (roll, pitch, yaw); None: level + GPS course
    initial_attitude_sigma_deg: tuple = (0.5, 0.5, 2.0)
    calibration: dict | None = None       # CalibResult JSON (labkit calibrate --json)
    static_period_s: tuple | None = None  # overrides the data's / the detected one
    static_min_s: float = 30.0            # a shorter static period is used, with a warning
    accel_bias_sigma0_mps2: float = 0.06  # data-sheet prior without a calibration (< 12 mg)
    gyro_drift_sigma0_dps: float = 0.5    # (< 1 deg/s)
    repeatability_accel_mps2: float = 0.008   # turn-on to turn-on (thesis: within 15 %)
    repeatability_gyro_dps: float = 0.035     # (thesis: within 10 %)
    heading_mount_sigma_deg: float = 1.0  # IMU x axis against the car's axis (the mount's yaw)
    nonholonomic: bool = True             # the car does not slide sideways
    nhc_sigma_mps: float = 0.05           # its lateral velocity at the rear axle (slip, sway)
    nhc_axle_offset_m: float = 3.0        # IMU at most this far from the rear axle: in a turn
    #                                       it moves sideways at yaw rate x offset
    nhc_period_s: float = 0.5             # one constraint every this many seconds
    arw_dps_rthz: float = 4.5 / 60.0
    vrw_mps_rthz: float = 1.0 / 60.0
    gyro_bias_instability_dps: float = 0.01
    accel_bias_instability_mps2: float = 5e-4
    bias_correlation_time_s: float = 100.0
    gps_uere_m: float = 2.5               # slowly varying position error per unit DOP
    gps_tau_s: float = 300.0              # its correlation time
    gps_fast_m: float = 1.0               # multipath: position error of seconds, per unit DOP
    gps_fast_tau_s: float = 10.0          # its correlation time
    gps_white_m: float = 0.5              # white position error per unit DOP
    gps_velocity_uere_mps: float = 0.05   # white velocity error per unit DOP
    gps_velocity_correlated_mps: float = 0.08   # correlated velocity error per unit DOP
    gps_velocity_tau_s: float = 3.0       # its correlation time (the receiver's velocity filter)
    gps_set_change_keep: float = 0.6     # correlation of the position error kept across a
    #                                       change of the satellites used (1: no jump modelled)
    estimate_gps_noise: bool = True       # scale the white noise from the innovations (>= 1)
    gps_noise_window_epochs: float = 240.0
    innovation_gate: float = 0.9999       # chi-square probability of a group's NIS (0: none)
    gate_max_epochs: int = 10             # a longer run of rejections is accepted
    vdop_per_hdop: float = 1.7            # VDOP where an epoch gives HDOP only
    dop_default: float = 2.5              # HDOP where an epoch gives no DOP at all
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
        for name in ("gps_tau_s", "bias_correlation_time_s", "history_rate_hz", "vdop_per_hdop",
                     "dop_default", "nhc_period_s"):
            if not getattr(self, name) > 0:
                bad(name, "must be > 0")
        if not 0 <= self.gps_set_change_keep <= 1:
            bad("gps_set_change_keep", "a correlation within [0, 1]")
        if not 0 <= self.innovation_gate < 1:
            bad("innovation_gate", f"a probability below 1 (0: no gate), got "
                                   f"{self.innovation_gate!r}")
        if self.estimate_gps_noise and not self.gps_noise_window_epochs >= 20:
            bad("gps_noise_window_epochs", "needs at least 20 epochs")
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

    def taus(self) -> np.ndarray:
        """Correlation times of the states beyond the 15: receiver errors (slow position N E D,
        velocity N E D), the mount's yaw (a constant), the fast position error N E D."""
        tv = self.gps_velocity_tau_s if self.gps_velocity_correlated_mps > 0 else 0.0
        tf = self.gps_fast_tau_s if self.gps_fast_m > 0 else 0.0
        return np.array([self.gps_tau_s] * 3 + [tv] * 3 + [np.inf] + [tf] * 3, float)

    def nhc_schedule(self, imu):
        """(every k-th IMU sample, variance per sample) of the lateral-velocity constraint:
        nhc_sigma^2 + (yaw rate x axle offset)^2, the rate averaged over the period."""
        t = np.asarray(imu.t_s, float)
        if not self.nonholonomic or t.size < 2:
            return 0, np.zeros(t.size)
        dt = float(np.median(np.diff(t)))
        every = max(1, int(round(self.nhc_period_s / dt)))
        wz = np.radians(np.asarray(imu.rate_dps, float)[:, 2])
        k = max(1, every)
        smooth = np.convolve(wz, np.ones(k) / k, mode="same")
        return every, self.nhc_sigma_mps**2 + (smooth * self.nhc_axle_offset_m) ** 2


@dataclass
class NavResult:
    """Per-row trajectory (history rows), per-GPS-epoch residuals, outages, segments, NEES.

    trajectory: t_s, lat_deg, lon_deg, h_m, vel_ned_mps (n, 3), roll/pitch/yaw_deg, sigma_ned_m
      (n, 3), cov_ne_m2 (n,), pos_cov_m2 (n, 6: NN NE ND EE ED DD), sigma_vel_mps (n, 3),
      sigma_att_deg (n, 3), accel_bias_mps2, gyro_drift_dps (n, 3), gps_error_state (n, 6:
      the receiver-error states u, unitless), gps_used (n,: a position fix used since the row
      before).
    epochs: t_s, has_fix, pdop, used_pos, used_vel, rejected_pos, rejected_vel, innovation (m, 6:
      N E D m, V_N V_E V_D m/s), innovation_sigma (m, 6), residual (m, 6: fix minus fused
      antenna), nis (m,), noise_scale (m, 2: white-noise sigma scale, position and velocity).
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


def run_filter(data: FieldData, options: NavOptions, init, gin: GpsInputs, q):
    """The compiled loop over the drive from the initial state; the raw output tuple."""
    imu = data.imu
    s = init.index
    t = np.ascontiguousarray(imu.t_s[s:], float)
    gyro = np.ascontiguousarray(np.radians(imu.rate_dps[s:]))
    accel = np.ascontiguousarray(imu.accel_mps2[s:], float)
    dt = float(np.median(np.diff(t)))
    every = max(1, int(round(1.0 / (options.history_rate_hz * dt))))
    adapt = float(options.gps_noise_window_epochs) if options.estimate_gps_noise else 0.0
    nhc_every, nhc_r = options.nhc_schedule(imu)
    return lk.run_loose(t, gyro, accel, np.ascontiguousarray(data.gps.t_s, float), gin.z_pos,
                        gin.z_vel, gin.scale, gin.rdiag, gin.use, gin.fix, gin.w_epoch, init.x,
                        np.zeros(lk.N_U), init.P, float(options.kappa), q, options.taus(),
                        np.asarray(data.lever_arm_m, float), every, gate_bounds(options),
                        int(options.gate_max_epochs), adapt, int(nhc_every),
                        np.ascontiguousarray(nhc_r[s:]), gin.set_change,
                        float(options.gps_set_change_keep))


def navigate(data: FieldData, options: NavOptions | None = None) -> NavResult:
    from labkit.nav import loose_stats

    options = options or NavOptions()
    options.validate()
    data.check()
    q, k_polled = options.noise_psd(data)
    init = initial_state(data, options, q)
    gin = gps_arrays(data, options)
    out = run_filter(data, options, init, gin, q)
    status, index = out[0], out[1]
    if status != lk.OK:
        t = data.imu.t_s[init.index:]
        raise LabkitError(f"navigate: filter stopped at IMU sample {init.index + index} "
                          f"(t = {t[index]:.3f} s): {_FAIL[status]}")
    return loose_stats.build_result(data, options, init, out, gin, k_polled)
