# A record with the table still, then the outer axis set turning: a controller that refuses the
# rate demand makes that step raise with the IMU streaming and every servo on.
name: exit_turn
description: Parked record of 2 s, then the outer axis to 6 deg/s for a 2 s record, then stop.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 1}
  - record: {duration_s: 2, label: static}
  - rate: {axis: outer, rate_dps: 6}
  - record: {duration_s: 2, label: turning}
  - stop: all
  - servo: off
