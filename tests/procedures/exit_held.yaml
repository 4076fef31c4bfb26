# A run that holds the table until the harness ends it with Ctrl-C: a second run started meanwhile
# must be refused, however long the machine takes to start it.
name: exit_held
description: Table parked at (0, 0, 0) deg, IMU continuous at 133 Hz, 0.5 s warm-up, 600 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 0.5}
  - record: {duration_s: 600, label: static}
  - servo: off
