"""`labkit stop` against a controller that refuses the stop: it stops again and again, saying so,
until the read-back confirms every axis off and open; given up by hand (Ctrl-C) it says the
table is not safe, exit status 3. Its locks are held the while: a run meanwhile is refused."""
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT

from labkit.sim.serve import SimConfig, start_in_process

pytestmark = pytest.mark.timeout(180)
NOT_YET = "not confirmed yet after"


def _live_table(faults):
    h = start_in_process(SimConfig(speed=1.0, seed=5, table_faults=faults))
    sim = h.__enter__()
    t, code, text = sim.table_sim.controller.execute(":Int:Close 1;:Dem:Rate 1,5;:Mode:Rate 1")
    assert code == 0, text
    return h, sim


def _stop(sim, tmp_path) -> subprocess.Popen:
    env = {**os.environ, "LABKIT_HOME": str(tmp_path / "home"), "PYTHONUNBUFFERED": "1",
           "LABKIT_LOCK_DIR": str(tmp_path / "locks"), "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "labkit", "stop", "--table",
                             sim.table_resource], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)


def test_stop_goes_on_until_the_controller_obeys(tmp_path):
    h, sim = _live_table({"refuse_stop": "both"})
    ctl = sim.table_sim.controller
    try:
        p = _stop(sim, tmp_path)
        first = p.stdout.readline() + p.stdout.readline()
        ctl.faults.refuse_stop_until_s = ctl.clock.now() + 2.0    # then it obeys
        rest, _ = p.communicate(timeout=120)
        out = first + rest
    finally:
        h.__exit__(None, None, None)
    assert NOT_YET in out, out
    assert p.returncode == 0 and "table safe: all axes off, interlocks open (read back" in out, out
    mode, interlock = ctl.execute(":Mode? 1;:Int? 1")[2].lower().split(";")
    assert interlock == "open" and mode in ("off", "abort")   # abort: braking, servo open


def test_stop_given_up_by_hand_says_the_table_is_not_safe(tmp_path):
    h, sim = _live_table({"refuse_stop": "both"})
    try:
        p = _stop(sim, tmp_path)
        seen = ""
        deadline = time.monotonic() + 60
        while NOT_YET not in seen and time.monotonic() < deadline:
            seen += p.stdout.readline()
        p.send_signal(signal.SIGINT)
        rest, _ = p.communicate(timeout=60)
    finally:
        h.__exit__(None, None, None)
    assert NOT_YET in seen, seen
    assert p.returncode == 3, seen + rest
    assert "TABLE NOT CONFIRMED SAFE" in rest and "given up by hand" in rest, seen + rest
