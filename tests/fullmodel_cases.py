"""Shared designs and simulated units for the full-model tests."""
from __future__ import annotations

from dataclasses import replace

from labkit.testing.fullmodel_synth import simulate, static_pieces
from labkit.sim.imu_errors import ImuErrorModel

# Six faces, four 45-degree tilts, then each axis along the outer axis at +-100 and +-150 deg/s.
ORIENTATIONS = ([(0, 0, 0), (0, 90, 0), (0, -90, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180),
                 (0, 45, 0), (0, 0, 45), (0, -45, 0), (0, 0, -135)]
                + [(0, 90, 0)] * 4 + [(0, 0, 90)] * 4 + [(0, 0, 0)] * 4)
RATES = [0.0] * 10 + [100.0, -100.0, 150.0, -150.0] * 3
MOUNT_RAD = (0.003, -0.002, 0.004)


def errors_only(base: ImuErrorModel | None = None) -> ImuErrorModel:
    """The default unit's constant errors with no noise, wander, low-pass or quantisation."""
    b = ImuErrorModel() if base is None else base
    return replace(ImuErrorModel.ideal(), bias_accel_mps2=b.bias_accel_mps2,
                   bias_gyro_dps=b.bias_gyro_dps, scale_factor_accel=b.scale_factor_accel,
                   scale_factor_gyro=b.scale_factor_gyro,
                   misalignment_accel_rad=b.misalignment_accel_rad,
                   misalignment_gyro_rad=b.misalignment_gyro_rad,
                   nonlinearity_accel_fs=b.nonlinearity_accel_fs,
                   nonlinearity_gyro_fs=b.nonlinearity_gyro_fs)


def unit(model: ImuErrorModel, seed: int, dwell_s: float = 10.0, orientations=None, rates=None):
    ori = ORIENTATIONS if orientations is None else orientations
    r = RATES if rates is None and orientations is None else rates
    return simulate(static_pieces(ori, dwell_s, warmup_s=30.0, rates_dps=r), model, seed=seed,
                    mount_misalignment_rad=MOUNT_RAD)
