# Exit-path procedure with the IMU polled (the host asks for every packet, so a silent unit
# shows only at a poll it does not answer): 2 Hz, 1 s warm-up, a 600 s record.
name: exit_polled_2hz
description: Table parked at (0, 0, 0) deg, IMU polled at 2 Hz, 1 s warm-up, 600 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: polled, rate_hz: 2}
  - warmup: {duration_s: 1}
  - record: {duration_s: 600, label: static}
  - servo: off
