# Static calibration record at 20 Hz (thesis experiment 4.1, 20 Hz case).
# Check it first:   labkit check procedures/static_20hz.yaml
# Then run it:      labkit run procedures/static_20hz.yaml
# Before starting: IMU mounted at the centre of the inner axis, x towards North, y East, z Down
# at table (0, 0, 0); nobody inside the table's guard; the IMU powered through the slip rings.
name: static_20hz
description: >
  Table parked at (0, 0, 0) deg, IMU polled at 20 Hz, 30 s warm-up then 10 min of
  static data. Same as static_133hz but at the rate the thesis used for its 20 Hz results.
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  # Park the table at zero: outer (yaw) zero is true North, so the IMU's x points North.
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # The IMU has no rate setting: labkit asks it for one packet every 50 ms (polled mode).
  - imu: {mode: polled, rate_hz: 20}
  # The sensors drift while they warm up: 30 s is the maker's recommended warm-up.
  - warmup: {duration_s: 30}
  # The calibration data: 600 s with the table still (12000 samples).
  - record: {duration_s: 600, label: static}
  # Fail the run (data is kept) if more than 0.1 % of the polls went unanswered or were corrupted.
  - check: {packet_loss_max: 0.001}
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
