# A short complete run: two runs against one table, a run that finds the table live, a controller
# that refuses the final stop.
name: exit_short
description: Table parked at (0, 0, 0) deg, IMU continuous at 133 Hz, 0.5 s warm-up, 3 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 0.5}
  - record: {duration_s: 3, label: static}
  - servo: off
