# The middle axis (limited to +-90 deg by station_middle_limited.yaml) turning at 6 deg/s from
# -60 deg through a record: the plan allows it inside its worst-case excursion, nothing more.
name: exit_limited_turn
description: Middle axis from -60 deg at +6 deg/s, IMU continuous, 10 s record, then stop.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: -60, inner_deg: 0}
  - imu: {mode: continuous}
  - rate: {axis: middle, rate_dps: 6.0, allow_limited_axis: true}
  - record: {duration_s: 10, label: turning}
  - stop: all
  - servo: off
