"""FieldData: what the field navigator reads (IMU samples, GPS epochs, lever arm, start site).

It is filled from a recorded field session or from a drive simulated in-process, truth attached
(labkit.flows.field_data): this module knows neither sessions nor simulators.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labkit.core.errors import LabkitError
from labkit.core.site import Site

NATIVE_RATE_HZ = 133.0


@dataclass
class ImuSeries:
    t_s: np.ndarray                   # (N,) sample instants, seconds on the session time base
    rate_dps: np.ndarray              # (N, 3)
    accel_mps2: np.ndarray            # (N, 3)
    nominal_rate_hz: float
    polled: bool                      # instantaneous samples of the native stream, one per poll
    native_rate_hz: float = NATIVE_RATE_HZ


@dataclass
class GpsSeries:
    t_s: np.ndarray                   # (M,) epochs on the same time base as the IMU
    has_fix: np.ndarray               # (M,) bool; False: no position (fields NaN)
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h_m: np.ndarray                   # ellipsoidal height of the antenna
    vel_ned_mps: np.ndarray           # (M, 3)
    pdop: np.ndarray
    hdop: np.ndarray
    vdop: np.ndarray
    n_sats: np.ndarray


@dataclass
class FieldTruth:
    """Simulation truth: the world (state(t), antenna(t)), its epochs and the IMU's constants."""

    world: object
    gps: object                       # labkit.sim.gps_errors.GpsEpochs
    accel_bias_mps2: np.ndarray
    gyro_bias_dps: np.ndarray


@dataclass
class FieldData:
    imu: ImuSeries
    gps: GpsSeries
    lever_arm_m: np.ndarray           # IMU -> antenna, IMU body axes
    site: Site                        # where the drive starts (for the report's local frame)
    static_period_s: tuple | None = None   # (t0, t1) parked at the start, for alignment
    truth: FieldTruth | None = None
    meta: dict = field(default_factory=dict)

    def check(self) -> None:
        """Shapes, finiteness and time order; a clear error naming the field."""
        imu, gps = self.imu, self.gps
        n, m = imu.t_s.size, gps.t_s.size
        if n < 10:
            raise LabkitError(f"field data: only {n} IMU samples")
        for name, a in (("imu.rate_dps", imu.rate_dps), ("imu.accel_mps2", imu.accel_mps2)):
            if a.shape != (n, 3):
                raise LabkitError(f"field data: {name} has shape {a.shape}, expected ({n}, 3)")
            if not np.isfinite(a).all():
                bad = int(np.flatnonzero(~np.isfinite(a).all(1))[0])
                raise LabkitError(f"field data: {name} is not finite at sample {bad}")
        if not (np.diff(imu.t_s) > 0).all():
            raise LabkitError("field data: imu.t_s must increase strictly")
        if m and not (np.diff(gps.t_s) > 0).all():
            raise LabkitError("field data: gps.t_s must increase strictly")
        for name in ("has_fix", "lat_deg", "lon_deg", "h_m", "pdop", "hdop", "vdop", "n_sats"):
            if np.shape(getattr(gps, name)) != (m,):
                raise LabkitError(f"field data: gps.{name} needs shape ({m},)")
        if np.shape(gps.vel_ned_mps) != (m, 3):
            raise LabkitError(f"field data: gps.vel_ned_mps needs shape ({m}, 3)")
        fix = np.asarray(gps.has_fix, bool)
        # a fix needs its horizontal position; a missing height, DOP or velocity component is
        # the model's business (labkit.nav.gps_input), not an error
        for name in ("lat_deg", "lon_deg"):
            if not np.isfinite(getattr(gps, name)[fix]).all():
                raise LabkitError(f"field data: gps.{name} is missing at an epoch with a fix")
        if np.shape(self.lever_arm_m) != (3,):
            raise LabkitError("field data: lever_arm_m needs 3 values")
