# The shipped rate_transfer with 4 s records instead of 10 s: the same 48 records, for the tests.
# Check it first:   labkit check procedures/rate_transfer.yaml
# Labels: up_px_r_p150 = +x up, outer axis at +150 deg/s (m150: -150 deg/s).
# The top rate is 150 deg/s, not 200: the IMU's range is +-200 deg/s and a 1 % scale factor,
# a 1 deg/s bias and the quadratic term on top of 200 deg/s would clip the output.
# Before starting: IMU at the centre of the inner axis, x North, y East, z Down at (0, 0, 0);
# the IMU cable free to follow the slip rings.
name: rate_transfer_short
description: >
  Rate transfer test (IEEE Std 1431 style): each IMU axis along the outer axis, up and
  down, the outer axis at +-10, 50, 100 and 150 deg/s, 4 s per rate at 133 Hz (the shipped rate_transfer with 4 s records, for the tests). Gives the
  gyro scale factors, misalignment and quadratic terms (and, from gravity along the spin axis,
  the accelerometer model).
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # Continuous mode: the unit's native 133 Hz, the rate the full model is validated at.
  - imu: {mode: continuous}
  # The biases settle with a 10 s time constant after power-up: six of them before any record.
  - warmup: {duration_s: 60}
  # IMU x up, along the outer axis: outer rate r turns the IMU about -x at r
  - position: {outer_deg: 0, middle_deg: 90, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_px_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # IMU x down, along the outer axis: outer rate r turns the IMU about +x at r
  - position: {outer_deg: 0, middle_deg: -90, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mx_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # IMU y up, along the outer axis: outer rate r turns the IMU about -y at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -90}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_py_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # IMU y down, along the outer axis: outer rate r turns the IMU about +y at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 90}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_my_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # IMU z up, along the outer axis: outer rate r turns the IMU about -z at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 180}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_pz_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # IMU z down, along the outer axis: outer rate r turns the IMU about +z at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 4, label: up_mz_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
