"""The GPS-IMU time offset of a recorded field run, against the simulators' truth, in virtual
time: the suite's form of the real-time replay (validation/field_timing.py, which runs a drive
through the ptys at `--speed 1` on a loaded machine).

The simulated unit answers each G with its newest sample 5 ms after the G arrives (a response
delay no reference documents), its replies reach the host 20-70 ms later (after the next G, for
many: a USB adapter on a busy PC) and a few bytes are corrupted. Stamped from their receive
times, such samples sit 20 ms late, the floor of that latency; stamped from their G's send
instant plus the unit's delay, they sit where the unit's delay says. The GPS epochs are placed
exactly in virtual time (tests/test_field_run.py), so the offset is the IMU's.

The requirement: GPS-IMU offset within 10 ms of the truth at real time on a loaded machine. In
virtual time the machine adds nothing, so the method's own error must leave that budget to the
machine: the offset must be what the model says to within a tenth of it, 1 ms. What the model
says: 0 when the units entry gives the unit's delay; when it does not, the samples are early by
what the entry's default gets wrong, and the fixes late against the IMU by as much.
"""
from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import ROOT, run_labkit, session_of
from labkit.session.store import SessionStore

sys.path.insert(0, str(ROOT / "validation"))
from field_timing import OFFSET_MAX_S, time_errors  # noqa: E402

SCENARIO = ROOT / "tests" / "scenarios" / "field_brief.yaml"
NATIVE_HZ = 133.0
LATCH_S = 0.005                      # the simulated unit takes its sample 5 ms after the G
UNIT_DELAY_S = LATCH_S - 0.5 / NATIVE_HZ   # ..the newest one then: half a period older, on average
METHOD_TOL_S = 0.1 * OFFSET_MAX_S
pytestmark = pytest.mark.e2e         # two runs in subprocesses, as a user runs them

PROCEDURE = """name: field_timing
table: none
steps:
  - imu: {mode: polled, rate_hz: 20}
  - gps: {period_s: 0.5, messages: [POS], on_link_loss: abort}
  - record: {label: static, duration_s: 170, parked: true, until: drive_start}
  - record: {label: drive, duration_s: 2870, until: drive_end}
"""

STATION = """base: builtin
imu:
  port: sim
  units:
    default:
{delay}      sim_errors:
        poll_latch_s: {latch}
        read_latency_min_s: 0.020
        read_latency_max_s: 0.070
"""


def field_run(tmp, known: bool):
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "proc.yaml").write_text(PROCEDURE)
    delay = f"      poll_delay_s: {UNIT_DELAY_S!r}\n" if known else ""
    (tmp / "station.yaml").write_text(STATION.format(delay=delay, latch=LATCH_S))
    return run_labkit("run", tmp / "proc.yaml", "--station", tmp / "station.yaml", "--scenario",
                      SCENARIO, "--seed", 5, "--sim-fault", "corrupt_byte_rate=0.002",
                      "--quiet", "--out", tmp / "out", timeout=400)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same drive twice: the units entry gives the unit's response delay, or it does not."""
    base = tmp_path_factory.mktemp("field_timing")
    with ThreadPoolExecutor(2) as pool:
        known, unknown = pool.map(lambda k: field_run(base / ("known" if k else "unknown"), k),
                                  (True, False))
    return {"known": known, "unknown": unknown}


def test_the_gps_imu_offset_is_what_the_model_says(runs):
    for r in runs.values():
        assert r.returncode == 0, r.stdout + r.stderr
    known = time_errors(session_of(runs["known"]))
    unknown = time_errors(session_of(runs["unknown"]))
    assert abs(known.offset_s) < METHOD_TOL_S
    # the entry's default: the newest sample at the G, 5 ms earlier than this unit's
    cm = SessionStore.open(session_of(runs["unknown"])).clock_model
    predicted = UNIT_DELAY_S - cm["response_delay_s"]
    assert predicted == pytest.approx(LATCH_S)
    assert abs(unknown.offset_s - predicted) < METHOD_TOL_S
    # the receiver's epochs themselves are exact: the offset is the IMU's
    assert abs(known.gps_median_s) < 1e-6 and abs(unknown.gps_median_s) < 1e-6


def test_the_session_records_the_method_and_its_uncertainty(runs):
    s = SessionStore.open(session_of(runs["known"]))
    cm = s.clock_model
    assert cm["applied_to_t_s"] and cm["method"] == "poll send time"
    assert cm["response_delay_s"] == pytest.approx(UNIT_DELAY_S)
    assert cm["response_delay_source"] == "units entry"
    # its stated 95 % (2 sigma) fits inside the requirement, and covers the error
    assert 2 * cm["uncertainty_s"] < OFFSET_MAX_S
    assert abs(time_errors(s.path).imu_median_s) <= 2 * cm["uncertainty_s"]
    # replies later than a poll period were put on their own G; corrupted ones left their G
    # unanswered, none was put on another
    p = cm["polls"]
    assert p["late"] > 0.2 * p["matched"] and p["marked"] == 0 and p["resyncs"] == 0
    assert 0 < p["unanswered"] <= s.quality["bad_packets"]
    rec = [r for r in s.record_times() if r["label"] == "drive"][0]
    assert "send instant" in rec["how"] and rec["uncertainty_s"] == cm["uncertainty_s"]
