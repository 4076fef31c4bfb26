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


# The requirement (README, docs/reliability.md): the table is safe within 0.5 s of simulated
# time of the event, for every fault, wherever on the telemetry's read grid it falls (each
# path's instant is its own fraction of a second). The one exception is a unit polled below
# about 4 Hz, which can only be heard to be silent at the first poll it does not answer: up to
# one poll period (0.5 s at 2 Hz) later, then the link timeout, within the same 0.5 s
# otherwise.
REQUIRED_S = 0.5
BOUNDS_S = {"imu_silent": REQUIRED_S, "imu_port_closed": REQUIRED_S,
            "imu_silent_polled": REQUIRED_S,
            "imu_silent_polled_2hz": 1.0 / 2.0 + REQUIRED_S,
            "interlock_fault": REQUIRED_S, "velocity_trip": REQUIRED_S,
            "interlock_fault_turning": REQUIRED_S, "interlock_fault_polled_slow": REQUIRED_S}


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
