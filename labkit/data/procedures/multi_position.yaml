# Multi-position static calibration: accelerometer model, mounting, gyro bias and g-sensitivity.
# Check it first:   labkit check procedures/multi_position.yaml
# Labels name the IMU-frame direction that points up: up_px_pz = (+x +z)/sqrt(2) up.
# Before starting: IMU at the centre of the inner axis, x North, y East, z Down at (0, 0, 0).
name: multi_position
description: >
  Eighteen static orientations: each IMU axis up and down, and the twelve bisectors of two
  axes up (each axis then at 45 deg), 40 s each at 133 Hz. Three gravity levels per axis
  (0, 0.71 g, 1 g, both signs) separate bias, scale factor and the quadratic term;
  labkit.calib.fullmodel.design_condition gives the condition number of the design (2.4).
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # Continuous mode: the unit's native 133 Hz, the rate the full model is validated at.
  - imu: {mode: continuous}
  # The biases settle with a 10 s time constant after power-up: six of them before any record.
  - warmup: {duration_s: 60}
  # IMU +x up
  - position: {outer_deg: 0, middle_deg: 90, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_px}
  # IMU -x up
  - position: {outer_deg: 0, middle_deg: -90, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mx}
  # IMU +y up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_py}
  # IMU -y up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_my}
  # IMU +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_pz}
  # IMU -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mz}
  # IMU +x + +y up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_px_py}
  # IMU +x + -y up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_px_my}
  # IMU -x + +y up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mx_py}
  # IMU -x + -y up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mx_my}
  # IMU +x + +z up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_px_pz}
  # IMU +x + -z up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_px_mz}
  # IMU -x + +z up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mx_pz}
  # IMU -x + -z up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_mx_mz}
  # IMU +y + +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -135}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_py_pz}
  # IMU +y + -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -45}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_py_mz}
  # IMU -y + +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 135}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_my_pz}
  # IMU -y + -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 45}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 40, label: up_my_mz}
  - check: {packet_loss_max: 0.001}
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
