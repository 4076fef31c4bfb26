# The outer axis brought to 6 deg/s at 2 deg/s^2 (far below the station's 275 deg/s^2): the
# controller is told the ramp's limit first, and the ramp takes 3 s.
name: ramp_2dps2
description: Outer axis from rest to 6 deg/s at 2 deg/s^2, 2 s at speed, then stop.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - rate: {axis: outer, rate_dps: 6, accel_dps2: 2}
  - wait: {duration_s: 2}
  - stop: all
  - servo: off
