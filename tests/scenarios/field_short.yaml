# A 114 s drive for the field-run tests: 25 s parked (static alignment), a straight, a right
# turn, a straight with an 8 s outage, a stop. The receiver's clock runs 0.4 s ahead.
name: field-short
seed: 21
start_utc: "2006-11-20T14:31:00Z"
start: {lat_deg: -23.2065, lon_deg: -45.8632, h_m: 598.0}
heading_deg: 314.0
mount_deg: [0.0, -0.49, 0.0]
lever_arm_m: [0.3, -1.0, -4.9]
path:
  legs:
    - straight_m: 200
    - {curve_deg: 90, radius_m: 40}
    - straight_m: 300
motion:
  max_accel_mps2: 1.0
  phases:
    - hold_s: 25
    - {speed_mps: 8, hold_s: 12}
    - {speed_mps: 4, hold_s: 16}
    - {speed_mps: 8, hold_s: 20}
    - {speed_mps: 0, hold_s: 3}
gps:
  rate_hz: 2
  clock_offset_s: 0.4
  outages:
    - {start_s: 62, end_s: 70}
