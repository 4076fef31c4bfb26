# One orientation, a short record: a session the full model does not apply to.
name: static_short
description: Table parked at (0, 0, 0) deg, IMU continuous at 133 Hz, 5 s warm-up, 30 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 5}
  - record: {duration_s: 30, label: static}
  - servo: off
