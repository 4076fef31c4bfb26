# A short copy of procedures/yaw_rate_6dps.yaml whose record lasts longer than any test lets it:
# the run is killed (kill -9) while the outer axis turns at 6 deg/s.
name: exit_yaw_6dps
description: Yaw to 6 deg, outer axis at 6 deg/s, IMU polled at 20 Hz, 1 s warm-up, 600 s record.
steps:
  - servo: on
  - position: {outer_deg: 6, middle_deg: 0, inner_deg: 0}
  - imu: {mode: polled, rate_hz: 20}
  - rate: {axis: outer, rate_dps: 6.0}
  - warmup: {duration_s: 1}
  - record: {duration_s: 600, label: yaw_rate_6dps}
  - stop: all
  - servo: off
