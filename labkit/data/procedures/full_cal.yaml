# Full calibration: multi-position static test and rate transfer in one run.
# Check it first:   labkit check procedures/full_cal.yaml
# Labels name the IMU-frame direction that points up (up_px_pz = (+x +z)/sqrt(2) up), and for
# the rate records the outer rate (up_px_r_m150 = +x up, outer at -150 deg/s).
# Before starting: IMU at the centre of the inner axis, x North, y East, z Down at (0, 0, 0);
# the IMU cable free to follow the slip rings.
name: full_cal
description: >
  Full calibration in one run: the eighteen static orientations of multi_position (20 s
  each), then the rate transfer of rate_transfer (10 s per rate), IMU temperature checked
  between the blocks (every packet carries it). Every parameter of labkit's full model.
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
  - record: {duration_s: 20, label: up_px}
  # IMU -x up
  - position: {outer_deg: 0, middle_deg: -90, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx}
  # IMU +y up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_py}
  # IMU -y up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_my}
  # IMU +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_pz}
  # IMU -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mz}
  # IMU +x + +y up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_px_py}
  # IMU +x + -y up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_px_my}
  # IMU -x + +y up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: -90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx_py}
  # IMU -x + -y up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 90}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx_my}
  # IMU +x + +z up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_px_pz}
  # IMU +x + -z up
  - position: {outer_deg: 0, middle_deg: 45, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_px_mz}
  # IMU -x + +z up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 180}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx_pz}
  # IMU -x + -z up
  - position: {outer_deg: 0, middle_deg: -45, inner_deg: 0}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx_mz}
  # IMU +y + +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -135}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_py_pz}
  # IMU +y + -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -45}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_py_mz}
  # IMU -y + +z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 135}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_my_pz}
  # IMU -y + -z up
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 45}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_my_mz}
  - check: {packet_loss_max: 0.001, temperature_min_c: 5, temperature_max_c: 70}
  # IMU x up, along the outer axis: outer rate r turns the IMU about -x at r
  - position: {outer_deg: 0, middle_deg: 90, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_px_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # IMU x down, along the outer axis: outer rate r turns the IMU about +x at r
  - position: {outer_deg: 0, middle_deg: -90, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mx_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # IMU y up, along the outer axis: outer rate r turns the IMU about -y at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: -90}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_py_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # IMU y down, along the outer axis: outer rate r turns the IMU about +y at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 90}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_my_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # IMU z up, along the outer axis: outer rate r turns the IMU about -z at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 180}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_pz_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # IMU z down, along the outer axis: outer rate r turns the IMU about +z at r
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_p10}
  - rate: {axis: outer, rate_dps: -10}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_m10}
  - rate: {axis: outer, rate_dps: 50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_p50}
  - rate: {axis: outer, rate_dps: -50}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_m50}
  - rate: {axis: outer, rate_dps: 100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_p100}
  - rate: {axis: outer, rate_dps: -100}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_m100}
  - rate: {axis: outer, rate_dps: 150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_p150}
  - rate: {axis: outer, rate_dps: -150}
  - wait: {duration_s: 2, reason: rate settles}
  - record: {duration_s: 10, label: up_mz_r_m150}
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - check: {temperature_min_c: 5, temperature_max_c: 70}
  - stop: all
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
