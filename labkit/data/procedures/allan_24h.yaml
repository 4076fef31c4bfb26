# Day-long static record for the Allan deviation: noise terms from angle random walk out to the
# bias instability floor and the rate random walk past it (taus up to a few hours).
# Check it first:   labkit check procedures/allan_24h.yaml
# Then run it:      labkit run procedures/allan_24h.yaml
# Before starting: IMU mounted at the centre of the inner axis, x North, y East, z Down at table
# (0, 0, 0); the room's temperature as steady as it can be kept for a day (the record logs the
# unit's own temperature with every sample: the report plots it beside the deviation).
# The session is about 1.2 GB (raw bytes and decoded samples); the run refuses to start on a
# disk without room for it.
name: allan_24h
description: >
  Table parked at (0, 0, 0) deg, IMU streaming continuously at its native 133 Hz,
  30 min warm-up then 24 h of static data: 11.5 M samples with their temperature.
steps:
  # Close the interlocks of all three axes: the table holds still for the whole day.
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  # Continuous (streaming) mode at the unit's native 133 Hz: every sample, no polling gaps.
  - imu: {mode: continuous}
  # A longer warm-up than the 30 s of a short record: the slow thermal settling of the housing
  # would otherwise show as a spurious rate random walk in the first hours.
  - warmup: {duration_s: 1800}
  # 24 h of record; the label names the segment the report's Allan deviation is taken over.
  - record: {duration_s: 86400, label: static}
  # Fail the run (data is kept) if more than 0.1 % of the packets were lost or corrupted, or the
  # unit ended outside the temperature range it is specified for (-40 to +71 degC).
  - check: {packet_loss_max: 0.001, temperature_min_c: -40, temperature_max_c: 71}
  # Open the interlocks: the table is left stopped and unpowered.
  - servo: off
