"""Every way a run ends early leaves the table safe, proven exit path by exit path.

Each path is a `labkit run` subprocess against the simulators, in virtual time: Ctrl-C once and
twice, SIGTERM, SIGHUP from a closed controlling terminal, SIGQUIT, a step that raises (the
controller refuses a command; a defect injected into labkit), a silent IMU, an IMU port that
vanishes, an interlock fault, a velocity trip. For each, from the simulator's own command log:
nothing but queries between the event and the plan's safe-stop lines, those lines exactly, the
mode and interlock read-back, then nothing; the session's status and reason; the console's end
lines (status, table safe, data quality, the session path last); the record continuous up to
the event; exit status 1. Times are the simulators' virtual clock, so the bounds (0.5 s from the
event to the safe state, 0.2 s for a Ctrl-C in a long wait) do not depend on machine load; the
wall-clock figures at x1 are validation/fault_campaign.py's.

The controller refusing the stop (exit status 3) is tested here too; a full disk is in
tests/test_reliability_disk.py, kill -9 in tests/test_reliability_crash.py.
"""
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import ROOT
from labkit.procedure.runner import TELEMETRY_HOLD_HZ_VIRTUAL

sys.path.insert(0, str(ROOT / "validation"))
from campaign import exits  # noqa: E402

pytestmark = pytest.mark.timeout(900)

NAMES = list(exits.EXIT_PATHS)


def _detail(r) -> str:
    return (f"rc {r.rc}, status {r.status!r}, reason {r.reason!r}, event at {r.t_event_s}, "
            f"stop {r.stop}, record {r.record}\nend lines: {r.end_lines}\n"
            f"console tail:\n" + "\n".join(r.console.splitlines()[-12:]))


@pytest.fixture(scope="module")
def exit_runs(tmp_path_factory):
    """Each exit path once, two runs at a time (virtual time: the data do not depend on it)."""
    work = tmp_path_factory.mktemp("exits")

    def one(name):
        try:
            return exits.run_exit(name, work / name, seed=11)
        except Exception as e:  # noqa: BLE001 - reported by that path's test
            return e

    with ThreadPoolExecutor(2) as pool:
        return dict(zip(NAMES, pool.map(one, NAMES)))


@pytest.mark.parametrize("name", NAMES)
def test_exit_path_ends_with_the_table_safe(exit_runs, name):
    r = exit_runs[name]
    if isinstance(r, Exception):
        raise r
    failed = exits.failed(exits.exit_checks(r))
    assert failed == [], f"{name}: {failed}\n{_detail(r)}"


def test_the_first_ctrl_c_ends_a_long_wait_within_0_2_s(exit_runs):
    r = exit_runs["sigint_in_wait"]
    assert not isinstance(r, Exception), r
    # the request's instant is the session's 'stop requested' event (the run's clock); the
    # safe state is the read-back's instant at the simulator
    assert r.latency_s <= exits.WAIT_WINDOW_S, _detail(r)
    steps = [m for _, _, m in r.events if m.startswith("step ")]
    assert steps[-1].startswith("step 3/4") and "wait 3600 s" in steps[-1], steps


def test_a_second_ctrl_c_is_recorded_and_goes_straight_to_the_safe_state(exit_runs):
    r = exit_runs["sigint_twice"]
    assert not isinstance(r, Exception), r
    asked = [m for _, _, m in r.events if m.startswith("stop requested")]
    assert len(asked) == 2 and asked[1].startswith("stop requested again (2)"), asked
    assert "twice: straight to the safe state" in r.reason


# A streaming IMU is called lost 0.25 s (the driver's link timeout) after its last byte; a
# polled one 0.25 s after the first poll it does not answer, which comes up to one poll period
# after the fault. The simulators hand the host their bytes at the clock's steps (0.1 s), so the
# last byte before the fault is seen up to 0.1 s after it. A table fault is seen at the next
# telemetry read: the exit procedure's faults come during its static record, where telemetry
# reads at the hold rate, but for the one during a turn, at the full rate. The safe stop then goes out at once: no clock step passes while the
# engine acts.
TICK_S = 0.1
HOLD_READ_S = 1.0 / TELEMETRY_HOLD_HZ_VIRTUAL
BOUNDS_S = {"imu_silent": 0.25 + TICK_S, "imu_port_closed": 0.25 + TICK_S,
            "imu_silent_polled": 0.05 + 0.25 + TICK_S,
            "imu_silent_polled_2hz": 0.5 + 0.25 + TICK_S,
            "interlock_fault": HOLD_READ_S, "velocity_trip": HOLD_READ_S,
            "interlock_fault_turning": TICK_S}


@pytest.mark.parametrize("name", sorted(BOUNDS_S))
def test_fault_to_safe_state_in_simulated_time(exit_runs, name):
    r = exit_runs[name]
    assert not isinstance(r, Exception), r
    assert r.latency_s <= BOUNDS_S[name] + 1e-6, _detail(r)


def test_a_step_that_raises_stores_its_traceback(exit_runs):
    for name in ("step_refused", "step_bug"):
        r = exit_runs[name]
        assert not isinstance(r, Exception), r
        tb = r.end.get("traceback") or ""
        assert "Traceback (most recent call last)" in tb, (name, tb)
    assert "ZeroDivisionError" in exit_runs["step_bug"].end["traceback"]


@pytest.mark.parametrize("mode", ["interlock", "both"])
def test_a_controller_that_refuses_the_stop_is_exit_status_3(tmp_path, mode):
    r = exits.run_refused_stop(mode, tmp_path)
    failed = exits.failed(exits.refused_checks(r))
    assert failed == [], f"{failed}\n{_detail(r)}\nguardian: {r.record.get('guardian')}"
    red = [ln for ln in r.end_lines if ln.startswith("TABLE NOT CONFIRMED SAFE")][0]
    assert "outer axis mode" in red and "interlock close" in red, red


def test_the_safe_stop_check_can_fail():
    """The log analysis must notice each way a stop can be wrong."""
    safe = [":Mode:Off 1", ":Int:Open 1", ":Util:Lock OFF"]
    back = ":Mode? 1;Mode? 2;Mode? 3;:Int? 1;Int? 2;Int? 3"
    good = [(1.0, ":Read:Pos? 1"), (2.0, safe[0]), (2.0, safe[1]), (2.0, safe[2]), (2.0, back)]
    r = exits.safe_stop_after(good, 1.9, safe)
    assert r["found"] and r["readback"] and r["after"] == [] and r["commands_between"] == []
    assert r["latency_s"] == pytest.approx(0.1)
    moved = good[:1] + [(1.95, ":Dem:Rate 1,5;:Mode:Rate 1")] + good[1:]
    assert exits.safe_stop_after(moved, 1.9, safe)["commands_between"]
    assert not exits.safe_stop_after(good[:3] + good[4:], 1.9, safe)["found"]
    assert exits.safe_stop_after(good + [(2.1, ":Int:Close 1")], 1.9, safe)["after"]
    assert not exits.safe_stop_after(good[:-1], 1.9, safe)["readback"]
    assert not exits.safe_stop_after(good, 2.5, safe)["found"]
