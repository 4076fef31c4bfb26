# A complete run that holds the table for some 15 s of real time: a second run started meanwhile
# must be refused, whatever the load of the machine that starts it.
name: exit_held
description: Table parked at (0, 0, 0) deg, IMU continuous at 133 Hz, 0.5 s warm-up, 12 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 0.5}
  - record: {duration_s: 12, label: static}
  - servo: off
