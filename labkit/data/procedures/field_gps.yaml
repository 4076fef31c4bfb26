# Field run (thesis section 4.4): the IMU and the GPS receiver in a car, no rate table.
# Check it first:   labkit check procedures/field_gps.yaml
# Then run it:      labkit run procedures/field_gps.yaml        (simulated drive 'short')
#                   labkit run procedures/field_gps.yaml --scenario thesis-route
#                   labkit run procedures/field_gps.yaml --imu /dev/ttyUSB0 --gps /dev/ttyUSB1
# Before starting: the car parked at the start point with the IMU x axis along the road, the
# antenna on its mast (the lever arm is the station's gps.lever_arm_m), the receiver tracking.
name: field_gps
description: >
  IMU polled at 20 Hz as in the thesis, the receiver's $PASHR,POS at 2 Hz; the car parked for
  the static alignment, then the drive. On a simulated drive the two records fit the
  scenario (until the car moves off, then to the drive's end); on real instruments they last
  the seconds given (the thesis route: 180 s parked, about 2870 s of driving).
table: none
steps:
  # The IMU has no rate setting: labkit asks it for one packet every 50 ms (polled mode).
  - imu: {mode: polled, rate_hz: 20}
  # All receiver output off, the interval to 0.5 s, then $PASHR,POS on; recorded from here on.
  # A receiver that goes silent ends the run (the data so far is kept).
  - gps: {period_s: 0.5, messages: [POS], on_link_loss: abort}
  # Parked: the navigator levels and aligns on this record. Do not move the car.
  - record: {label: static, duration_s: 170, parked: true, until: drive_start}
  # The drive.
  - record: {label: drive, duration_s: 2870, until: drive_end}
  # Fail the run (data kept) if more than 0.1 % of the polls went unanswered or were corrupted.
  - check: {packet_loss_max: 0.001}
