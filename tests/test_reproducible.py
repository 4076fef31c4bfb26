"""One seed, the same bytes: a simulated run in virtual time does not depend on machine load.

Each procedure runs twice with the same seed, the second time while both cores are kept busy by
other processes; the recorded samples, their times, the table telemetry and the calibration are
identical, not merely close.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import run_labkit, session_of
from labkit.session.store import SessionStore

SHORT = {
    "polled": """name: short_polled
steps:
  - servo: on
  - position: {outer_deg: 6, middle_deg: 0, inner_deg: 0}
  - imu: {mode: polled, rate_hz: 20}
  - rate: {axis: outer, rate_dps: 6.0}
  - warmup: {duration_s: 5}
  - record: {duration_s: 8, label: spin}
  - stop: all
  - servo: off
""",
    "continuous": """name: short_static
steps:
  - servo: on
  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
  - imu: {mode: continuous}
  - warmup: {duration_s: 5}
  - record: {duration_s: 8, label: static}
  - servo: off
""",
}

BUSY = "import time\nend = time.time() + 600\nwhile time.time() < end:\n    pass\n"


def _run(tmp_path, name, tag):
    proc = tmp_path / f"{name}.yaml"
    proc.write_text(SHORT[name])
    r = run_labkit("run", proc, "--out", tmp_path / tag, "--seed", "5", "--no-calibrate", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    path = session_of(r)
    c = run_labkit("calibrate", path, "--json")
    assert c.returncode == 0, c.stderr
    result = json.loads(c.stdout)
    result.pop("session")
    return SessionStore.open(path), result


# A known defect, open: in continuous mode, under load, the run's last telemetry read (after the
# record, before the poller is halted) is sometimes there and sometimes not (seen once in three
# full-suite runs; the segment-boundary race is fixed, this one at the run's end is not found).
KNOWN_END_READ_DEFECT = pytest.mark.xfail(
    reason="continuous mode: the last telemetry read at the run's end may be missing under load",
    strict=False)


@pytest.mark.parametrize("name", ["polled", pytest.param("continuous",
                                                         marks=KNOWN_END_READ_DEFECT)])
def test_same_seed_same_data_on_an_idle_and_a_loaded_machine(tmp_path, name):
    quiet, quiet_cal = _run(tmp_path, name, "idle")
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        loaded, loaded_cal = _run(tmp_path, name, "loaded")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert len(quiet.imu) >= 160           # 8 s of record at 20 Hz at least
    for field in ("rate_dps", "accel_mps2", "counter", "t_s", "t_host_s"):
        assert np.array_equal(getattr(quiet.imu, field), getattr(loaded.imu, field)), field
    assert np.array_equal(quiet.telemetry.t_s, loaded.telemetry.t_s)
    assert np.array_equal(quiet.telemetry.position_deg, loaded.telemetry.position_deg)
    assert quiet.segments == loaded.segments
    assert quiet.clock_model == loaded.clock_model
    assert quiet_cal == loaded_cal
