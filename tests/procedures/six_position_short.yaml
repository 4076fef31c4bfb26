# A shortened six-position test for the end-to-end tests: the shipped six_position with
# 20 s records and a 30 s warm-up (three warm-up time constants), so a virtual-time run takes
# seconds. The design (six orientations, each axis up and down) is the shipped one.
name: six_position_short
description: Six-position static test, 20 s per position (test copy of six_position).
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 30}
  - orient: {x: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_px}
  - orient: {x: down}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mx}
  - orient: {y: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_py}
  - orient: {y: down}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_my}
  - orient: {z: up}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_pz}
  - orient: {z: down, x: north}
  - wait: {duration_s: 2, reason: settle}
  - record: {duration_s: 20, label: up_mz}
  - servo: off
