"""kill -9 of `labkit run` while the outer axis turns at 6 deg/s (a short copy of
yaw_rate_6dps): the guardian, with a connection of its own to the controller, sends the safe-stop
lines after the kill and reads mode and interlocks back; its record is beside the session
(`.labkit/<stem>.guardian.json`, confirmed) and `labkit info` shows it; the session reads as
`unclosed`, continuous up to its last flush.

In virtual time (as here) the simulated clock stops with the run, so the guardian's lines carry
the instant of the kill and the check is their order: the run's last telemetry, then the safe
stop, then the read-back, nothing else. validation/fault_campaign.py times 20 trials at x1.
The campaign's figure for what a kill loses is wall time; here it is simulated time: at most
one flush interval in virtual time (VIRTUAL_FLUSH_S = 2 s) plus one telemetry period.
"""
import random
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import crash  # noqa: E402

from labkit.session.writer import VIRTUAL_FLUSH_S  # noqa: E402

pytestmark = pytest.mark.timeout(600)
LOST_MAX_S = VIRTUAL_FLUSH_S + 0.1


@pytest.mark.parametrize("seed", [2024, 7])
def test_kill9_while_turning_the_guardian_stops_the_table(tmp_path, seed):
    r = crash.kill_trial(tmp_path, random.Random(seed), seed=seed)
    failed = [k for k, ok in crash.kill_checks(r, LOST_MAX_S).items() if not ok]
    detail = {k: v for k, v in vars(r).items() if k != "info"}
    assert failed == [], f"{failed}\n{detail}\n{r.info}"


def test_the_kill_checks_can_fail():
    bad = crash.KillTrial(seed=0, speed=None, delay_s=0.0, run_stopped_table=True)
    failed = [k for k, ok in crash.kill_checks(bad, LOST_MAX_S).items() if not ok]
    assert len(failed) == len(crash.kill_checks(bad, LOST_MAX_S))
