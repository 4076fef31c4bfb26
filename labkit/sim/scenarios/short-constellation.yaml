# The `short` drive (same road, motion, outages and PDOP-7 stretch) with the second receiver
# model: satellites rising and setting (HDOP 0.9-2.3 where fixes are used), errors on three time
# scales with jumps at changes of the satellite set, and time-correlated Doppler velocity
# (labkit/sim/gps_errors.py, ConstellationGps). The navigator's own assumptions are the first
# model's; this one is there to test it on data they do not describe.
name: short-constellation
seed: 11
start: {lat_deg: -23.2065, lon_deg: -45.8632, h_m: 598.0}
heading_deg: 314.0
mount_deg: [0.0, -0.49, 0.0]          # IMU case on the car floor, pitched as in the thesis
lever_arm_m: [0.3, -1.0, -4.9]        # antenna on a mast at the car's left side
path:
  transition_m: 20
  legs:
    - straight_m: 2300
    - {curve_deg: 90, radius_m: 60}
    - straight_m: 2100
    - {curve_deg: -120, radius_m: 40}
    - straight_m: 800
  height: [[0, 0], [900, 3.0], [2000, -1.5], [3500, 2.0]]
motion:
  max_accel_mps2: 1.0
  phases:
    - hold_s: 60                      # parked
    - {speed_mps: 12, hold_s: 160}
    - {speed_mps: 5, hold_s: 55}      # the right turn
    - {speed_mps: 12, hold_s: 150}
    - {speed_mps: 0, hold_s: 20}      # a stop
    - {speed_mps: 4, hold_s: 45}      # the left curve
    - {speed_mps: 10, hold_s: 20}
    - {speed_mps: 0, hold_s: 5}
gps:
  rate_hz: 2
  model: constellation
  outages:
    - {start_s: 110, end_s: 130}
    - {start_s: 340, end_s: 370}
  pdop_spikes:
    - {start_s: 160, end_s: 200, pdop: 7.0, jump_m: 15.0, jump_down_m: 10.0}
