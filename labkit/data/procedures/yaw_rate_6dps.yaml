# Semi-dynamic calibration record (thesis experiment 4.2): the outer (yaw) axis turns at a
# constant 6 deg/s while the IMU is polled at 20 Hz. The known rate makes the yaw gyro's scale
# factor and the heading observable.
# Check it first:   labkit check procedures/yaw_rate_6dps.yaml
# Then run it:      labkit run procedures/yaw_rate_6dps.yaml
# Before starting: IMU mounted at the centre of the inner axis, x towards North, y East, z Down
# at table (0, 0, 0); nobody inside the table's guard; the IMU cable free to follow the slip rings.
name: yaw_rate_6dps
description: >
  Table to yaw 6 deg, outer axis at a constant 6 deg/s, IMU polled at 20 Hz,
  30 s warm-up, 5 min record, then the table stops.
steps:
  # Close the interlocks of all three axes: the table now holds where it is.
  - servo: on
  # Start from yaw 6 deg, pitch and roll level (the thesis's initial attitude).
  - position: {outer_deg: 6, middle_deg: 0, inner_deg: 0}
  # 20 Hz by polling, as in the thesis's rate experiment.
  - imu: {mode: polled, rate_hz: 20}
  # Start turning the outer axis; labkit waits until the rate is steady before going on.
  - rate: {axis: outer, rate_dps: 6.0}
  # Warm-up while turning, so the record starts with the rate settled and the sensors warm.
  - warmup: {duration_s: 30}
  # The calibration data: 300 s at 6 deg/s (five full turns of the outer axis).
  - record: {duration_s: 300, label: yaw_rate_6dps}
  # Fail the run (data is kept) if the IMU lost packets or the table's rate wandered.
  - check: {packet_loss_max: 0.001, rate_steady: {axis: outer, tolerance_dps: 0.01}}
  # Bring the outer axis to rest; it holds position with the servo still on.
  - stop: all
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
