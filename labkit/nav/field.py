"""FieldData: what the field navigator reads (IMU samples, GPS epochs, lever arm, start site).

A recorded field session fills it from its IMU and gps groups; `field_data_from_scenario` fills
it by simulating a drive in-process (the IMU through labkit.sim.imu_errors.SensorProcess, the
very error chain of the IMU simulator; the GPS through labkit.sim.gps_errors), with the truth
attached for validation.
"""
from __future__ import annotations

import math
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


def field_data_from_scenario(scenario, seed: int | None = None, imu_rate_hz: float = 20.0,
                             polled: bool = True, native_rate_hz: float = NATIVE_RATE_HZ,
                             imu_errors=None, power_on_s: float = -120.0) -> FieldData:
    """Simulate a drive: IMU samples (polled or continuous) and GPS epochs, truth attached.

    The unit runs at native_rate_hz from power_on_s; a polled record keeps, at each poll, the
    newest native sample (so each sample carries the native stream's noise); a continuous one
    keeps them all. seed: None takes the scenario's.
    """
    from labkit.sim.gps_errors import ScenarioGps
    from labkit.sim.imu_errors import ImuErrorModel, SensorProcess
    from labkit.sim.scenario import Scenario, load_scenario
    from labkit.sim.vehicle import VehicleWorld

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    world = VehicleWorld(sc)
    s_turn_on, s_noise, s_gps = np.random.SeedSequence(sc.seed if seed is None else seed).spawn(3)
    model = ImuErrorModel() if imu_errors is None else imu_errors
    turn_on = model.draw_turn_on(np.random.default_rng(s_turn_on))
    sensor = SensorProcess(model, turn_on, native_rate_hz, power_on_s, s_noise)
    k0 = math.ceil(-power_on_s * native_rate_hz - 1e-9)
    k1 = math.floor((world.duration_s - power_on_s) * native_rate_hz + 1e-9)
    t_int = power_on_s + np.arange(k0, k1 + 1) / native_rate_hz
    rate, accel = np.empty((t_int.size, 3)), np.empty((t_int.size, 3))
    for a in range(0, t_int.size, 50_000):          # bounded memory for long drives
        sl = slice(a, a + 50_000)
        w, f = world.imu_inputs(t_int[sl])
        rate[sl], accel[sl], _ = sensor.step(t_int[sl], np.rad2deg(w), f)
    if polled and imu_rate_hz < native_rate_hz:
        t_poll = np.arange(0.0, world.duration_s, 1.0 / imu_rate_hz)
        idx = np.floor((t_poll - power_on_s) * native_rate_hz + 1e-9).astype(int) - k0
        idx = np.unique(np.clip(idx, 0, t_int.size - 1))
        t_int, rate, accel = t_int[idx], rate[idx], accel[idx]
        nominal = imu_rate_hz
    else:
        polled, nominal = False, native_rate_hz
    gps_src = ScenarioGps(world, s_gps)
    e = gps_src.fixes(gps_src.epoch_times(0.0, world.duration_s))
    gps = GpsSeries(e.t_s, e.has_fix, e.lat_deg, e.lon_deg, e.h_m, e.vel_ned_mps, e.pdop,
                    e.hdop, e.vdop, e.n_sats)
    parked = world.speed.parked_at_start_s
    static = (0.0, float(parked)) if parked > 0 else None
    return FieldData(
        imu=ImuSeries(t_int, rate, accel, float(nominal), bool(polled), native_rate_hz),
        gps=gps, lever_arm_m=np.asarray(sc.lever_arm_m, float), site=world.site,
        static_period_s=static,
        truth=FieldTruth(world, e, turn_on.bias_accel_mps2.copy(), turn_on.bias_gyro_dps.copy()),
        meta={"scenario": sc.name, "seed": sc.seed if seed is None else seed,
              "start_utc": sc.start_utc,
              "simulated": True, "gps_model": sc.gps.model_dump()})
