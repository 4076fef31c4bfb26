# Static calibration record at the IMU's full rate (thesis experiment 4.1, 133 Hz case).
# Check it first:   labkit check procedures/static_133hz.yaml
# Then run it:      labkit run procedures/static_133hz.yaml
# Before starting: IMU mounted at the centre of the inner axis, x towards North, y East, z Down
# at table (0, 0, 0); nobody inside the table's guard; the IMU powered through the slip rings.
name: static_133hz
description: >
  Table parked at (0, 0, 0) deg, IMU streaming continuously at its native 133 Hz,
  30 s warm-up then 10 min of static data for bias and drift estimation.
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  # Park the table at zero: outer (yaw) zero is true North, so the IMU's x points North.
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # Continuous (streaming) mode runs at the unit's native 133 Hz; no polling.
  - imu: {mode: continuous}
  # The sensors drift while they warm up: 30 s is the maker's recommended warm-up.
  - warmup: {duration_s: 30}
  # The calibration data: 600 s with the table still. The label names the segment in the session.
  - record: {duration_s: 600, label: static}
  # Fail the run (data is kept) if more than 0.1 % of the packets were lost or corrupted.
  - check: {packet_loss_max: 0.001}
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
