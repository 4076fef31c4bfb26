"""Synthetic IMU records with injected truth, for tests and validation.

True inputs come from labkit.sim.world.World.imu_inputs with held gimbals (table parked, or the
outer axis turning at a constant rate); the sensor adds constant biases and white noise whose
density is the random walk (ARW, VRW): per-sample sigma = density * sqrt(rate_hz). A mounting
rotation (`mount_rad`, the IMU case turned on the table) changes what the sensors see and not the
reference segment: the calibration is not told of it, as on the bench.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labkit.calib.data import CalibInput, Segment
from labkit.core.site import LABSIM, Site
from labkit.sim.world import HeldGimbal, World


@dataclass
class SynthTruth:
    accel_bias_mps2: np.ndarray
    gyro_drift_dps: np.ndarray
    arw_dps_rthz: float
    vrw_mps_rthz: float


def make_session(duration_s: float = 60.0, rate_hz: float = 20.0,
                 accel_bias_mps2=(0.0, 0.0, 0.0), gyro_drift_dps=(0.0, 0.0, 0.0),
                 arw_dps_rthz: float = 4.5 / 60.0, vrw_mps_rthz: float = 1.0 / 60.0,
                 yaw_rate_dps: float = 0.0, attitude_deg=(0.0, 0.0, 0.0),
                 seed: int = 0, site: Site = LABSIM, t0_s: float = 0.0,
                 mount_rad=(0.0, 0.0, 0.0)):
    """One-segment record: static at attitude_deg, or (yaw_rate_dps != 0) a constant yaw rate.

    Returns (CalibInput, SynthTruth). attitude_deg is (roll, pitch, yaw) of the IMU case at t0_s.
    """
    n = int(round(duration_s * rate_hz)) + 1
    t = t0_s + np.arange(n) / rate_hz
    roll, pitch, yaw = attitude_deg
    gimbals = {"outer": HeldGimbal(yaw, yaw_rate_dps, t0_s),
               "middle": HeldGimbal(pitch), "inner": HeldGimbal(roll)}
    world = World(site=site, gimbals=gimbals,
                  mount_misalignment_rad=tuple(float(v) for v in mount_rad))
    w_true, f_true = world.imu_inputs(t)
    rng = np.random.default_rng(seed)
    sd_g = math.radians(arw_dps_rthz) * math.sqrt(rate_hz)
    sd_a = vrw_mps_rthz * math.sqrt(rate_hz)
    bg_rps = np.deg2rad(np.asarray(gyro_drift_dps, float))
    gyro_rps = w_true + bg_rps + sd_g * rng.standard_normal((n, 3))
    accel = f_true + np.asarray(accel_bias_mps2, float) + sd_a * rng.standard_normal((n, 3))
    kind = "rate" if yaw_rate_dps else "static"
    seg = Segment(label=kind, kind=kind, t_start_s=float(t[0]), t_end_s=float(t[-1]),
                  attitude_deg=tuple(float(a) for a in attitude_deg),
                  yaw_rate_dps=float(yaw_rate_dps))
    data = CalibInput(t_s=t, rate_dps=np.rad2deg(gyro_rps), accel_mps2=accel, segments=[seg],
                      site=site, nominal_rate_hz=float(rate_hz),
                      meta={"synthetic": True, "seed": seed,
                            "mount_rad": [float(v) for v in mount_rad]})
    truth = SynthTruth(np.asarray(accel_bias_mps2, float), np.asarray(gyro_drift_dps, float),
                       float(arw_dps_rthz), float(vrw_mps_rthz))
    return data, truth


def random_biases(rng: np.random.Generator, accel_sigma_mps2: float, gyro_sigma_dps: float):
    """Turn-on biases drawn from zero-mean normals: (accel (3,) m/s^2, gyro (3,) deg/s)."""
    return accel_sigma_mps2 * rng.standard_normal(3), gyro_sigma_dps * rng.standard_normal(3)
