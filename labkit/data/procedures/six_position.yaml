# Six-position static calibration of the accelerometers (and the gyro biases and g-sensitivity).
# Check it first:   labkit check procedures/six_position.yaml
# Labels name the IMU-frame direction that points up: up_px = +x up, up_mz = -z up (z down).
# `orient` names where an IMU axis points; labkit turns it into table angles (labkit check
# prints them) from the station's mounting convention.
# Before starting: IMU at the centre of the inner axis, x North, y East, z Down at (0, 0, 0).
name: six_position
description: >
  Six-position static test (IEEE Std 1293 style): each IMU axis up and then down, using the
  middle and inner axes, 90 s per position at 133 Hz. Gives the accelerometer biases, scale
  factors, non-orthogonality, the mounting tilt and the quadratic terms, and the gyro biases
  and g-sensitivity.
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # Continuous mode: the unit's native 133 Hz, the rate the full model is validated at.
  - imu: {mode: continuous}
  # The biases settle with a 10 s time constant after power-up: six of them before any record.
  - warmup: {duration_s: 60}
  # IMU +x up (the table: middle +90 deg)
  - orient: {x: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_px}
  # IMU -x up (middle -90 deg)
  - orient: {x: down}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_mx}
  # IMU +y up (inner -90 deg)
  - orient: {y: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_py}
  # IMU -y up (inner +90 deg)
  - orient: {y: down}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_my}
  # IMU +z up (inner 180 deg)
  - orient: {z: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_pz}
  # IMU -z up: back at table zero
  - orient: {z: down, x: north}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 90, label: up_mz}
  - check: {packet_loss_max: 0.001}
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
