# Exit-path procedure with the IMU polled slowly (0.2 Hz): after a first Ctrl-C the record waits
# up to a second of clock time for its last sample, long enough for a second Ctrl-C to cut it.
name: exit_polled_slow
description: Table parked at (0, 0, 0) deg, IMU polled at 0.2 Hz, 1 s warm-up, 600 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: polled, rate_hz: 0.2}
  - warmup: {duration_s: 1}
  - record: {duration_s: 600, label: static}
  - servo: off
