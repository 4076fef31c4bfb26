# Exit-path procedure: a record far longer than any test lets it run, so that a signal or an
# injected fault always lands inside it. Used by tests/test_run_exits.py and
# validation/fault_campaign.py (the events come from the harness or `--sim-fault`).
name: exit_static
description: Table parked at (0, 0, 0) deg, IMU continuous at 133 Hz, 1 s warm-up, 600 s record.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 1}
  - record: {duration_s: 600, label: static}
  - servo: off
