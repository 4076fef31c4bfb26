# A 18 s drive for the time-matching tests: 8 s parked, a straight, a stop. The receiver's
# clock runs 0.3 s ahead of the world's.
name: field-brief
seed: 23
start_utc: "2006-11-20T14:31:00Z"
start: {lat_deg: -23.2065, lon_deg: -45.8632, h_m: 598.0}
heading_deg: 314.0
mount_deg: [0.0, -0.49, 0.0]
lever_arm_m: [0.3, -1.0, -4.9]
path:
  legs:
    - straight_m: 100
motion:
  max_accel_mps2: 1.0
  phases:
    - hold_s: 8
    - {speed_mps: 4, hold_s: 4}
    - {speed_mps: 0, hold_s: 1}
gps:
  rate_hz: 2
  clock_offset_s: 0.3
