# A long wait with the servo on: the first Ctrl-C must end it at once.
name: exit_wait
description: Table parked at (0, 0, 0) deg, then an hour's wait.
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - wait: {duration_s: 3600, reason: a long settle}
  - servo: off
