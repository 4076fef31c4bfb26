# The thesis's drive in kind (section 4.4): parked at P1 for the alignment with the IMU x axis
# along the road (heading 314 deg), a straight ~1.1 km to P2 lined with trees and buildings
# (GPS outages of 8-25 s, PDOP spikes above 5 with position jumps), a curved leg to P3, then
# town driving with turns, stops and a few more gaps, 0-11 m/s, ~3050 s in all. The route is
# invented (the thesis's coordinates are lost); the start is near INPE.
name: thesis-route
seed: 2008
start: {lat_deg: -23.2065, lon_deg: -45.8632, h_m: 598.0}
heading_deg: 314.0
mount_deg: [0.0, -0.49, 0.0]
lever_arm_m: [0.3, -1.0, -4.9]        # mast 5.21 m above the ground at the car's left side
path:
  transition_m: 20
  legs:
    - straight_m: 1100                # P1 -> P2
    - {curve_deg: 60, radius_m: 250}  # P2 -> P3, curved
    - {curve_deg: -45, radius_m: 300}
    - {curve_deg: 30, radius_m: 400}
    - straight_m: 800
    - {curve_deg: 90, radius_m: 25}   # a right turn at a crossing
    - straight_m: 2500
    - {curve_deg: -90, radius_m: 25}
    - straight_m: 3000
    - {curve_deg: 120, radius_m: 40}
    - straight_m: 3000
    - {curve_deg: -90, radius_m: 25}
    - straight_m: 4500
  height: [[0, 0], [1100, 4.0], [3000, -2.0], [6000, 6.0], [10000, 1.0], [15800, 3.0]]
motion:
  max_accel_mps2: 1.0
  phases:
    - {hold_s: 180}
    - {speed_mps: 8, hold_s: 128.49}
    - {speed_mps: 7, hold_s: 40.26}
    - {hold_s: 33.66}
    - {hold_s: 29.92}
    - {speed_mps: 9, hold_s: 36.26}
    - {speed_mps: 0}
    - {hold_s: 90}
    - {speed_mps: 9, hold_s: 27.19}
    - {speed_mps: 3, hold_s: 19.76}
    - {speed_mps: 9, hold_s: 125.15}
    - {speed_mps: 0}
    - {hold_s: 90}
    - {speed_mps: 9, hold_s: 123.7}
    - {speed_mps: 3, hold_s: 19.76}
    - {speed_mps: 11, hold_s: 126.82}
    - {speed_mps: 0}
    - {hold_s: 90}
    - {speed_mps: 11, hold_s: 111.32}
    - {speed_mps: 4, hold_s: 25.94}
    - {speed_mps: 9, hold_s: 158.49}
    - {speed_mps: 0}
    - {hold_s: 90}
    - {speed_mps: 9, hold_s: 146.53}
    - {speed_mps: 3, hold_s: 19.76}
    - {speed_mps: 6, hold_s: 410.29}
    - {speed_mps: 0}
    - {hold_s: 90}
    - {speed_mps: 6, hold_s: 318.71}
    - {speed_mps: 0, hold_s: 280}
gps:
  rate_hz: 2
  outages:
    - {start_s: 215, end_s: 223}
    - {start_s: 240, end_s: 265}
    - {start_s: 290, end_s: 300}
    - {start_s: 1500, end_s: 1515}
  pdop_spikes:
    - {start_s: 225, end_s: 237, pdop: 6.5, jump_m: 8.0, jump_down_m: 12.0}
    - {start_s: 268, end_s: 286, pdop: 8.0, jump_m: 12.0, jump_down_m: 20.0}
    - {start_s: 2200, end_s: 2230, pdop: 5.5, jump_m: 5.0, jump_down_m: 6.0}
