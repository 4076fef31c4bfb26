"""The engine against the whole bench in this process, in virtual time (labkit.testing): steps,
stop requests, faults and the safe stop, each in milliseconds of wall time and the same on any
machine."""
import threading

import numpy as np
import pytest

from labkit.core.station import default_station, load_station_text
from labkit.core.status import EndStatus
from labkit.procedure.plan import compile_plan_text
from labkit.sim.acutrol import TableFaults
from labkit.sim.imu400 import ImuFaults
from labkit.testing import SimulatedBench

STATION = default_station()
HEAD = ["name: t", "steps:", "  - servo: on", "  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}",
        "  - imu: {mode: continuous}"]


def plan_of(*lines, station=STATION):
    return compile_plan_text("\n".join(HEAD + list(lines)) + "\n", station)


def events(bench):
    from labkit.session.store import SessionStore
    return SessionStore.open(bench.writer.path).events


def assert_safe_at_the_end(bench, plan):
    """The last command lines are the safe stop, and the table reads back off and open."""
    cmds = bench.commands()
    assert cmds[-len(plan.safe_stop_acl):] == list(plan.safe_stop_acl)
    assert all(bench.table_sim.gimbal(a).interlock in ("open", "fault")
               for a in ("outer", "middle", "inner"))


def test_a_completed_plan_sends_exactly_its_lines(tmp_path):
    plan = plan_of("  - warmup: {duration_s: 2}", "  - record: {duration_s: 10, label: level}",
                   "  - check: {packet_loss_max: 0.0, timing_faults_max: 0}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.COMPLETED and end.table_safe
        assert bench.commands() == plan.command_lines()
        rec = bench.engine.segments[-1]
        assert rec.label == "level" and abs(rec.n_samples - 10 * 133) <= 1   # edges: +-1
        assert bench.engine.recorder.timing.faults == 0
        assert end.safe_stop.attempts == 1 and end.found_live is None
        # the run's clock model is to time the samples by the unit's counter (the runner stores
        # it; the reader applies it): its tick within 1/fs over the record of the simulator's
        # (the earliest read of each interval is at most one sample period late)
        from labkit.session.store import SessionStore
        m = bench.engine.clock_model
        assert m["applied_to_t_s"], m
        c = SessionStore.open(bench.writer.path).imu.counter_ext
        assert abs(m["tick_s"] - bench.imu_sim.truth.tick_s) * int(c[-1] - c[0]) < 1 / 133.0


def test_a_stop_request_ends_a_long_wait_within_a_fifth_of_a_second(tmp_path):
    plan = plan_of("  - wait: {duration_s: 500}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        engine = bench.make_engine(plan)
        asked = {}

        def ask_at_20_s():
            # a participant that waits with the others: it asks at exactly t = 20 s
            with bench.clock.participant("operator"):
                bench.clock.sleep(20.0)
                asked["t"] = bench.clock.now()
                engine.request_stop("operator interrupt (Ctrl-C)")

        th = threading.Thread(target=ask_at_20_s)
        th.start()
        end = engine.run()
        th.join(5)
        assert end.status == EndStatus.INTERRUPTED and "Ctrl-C" in end.reason
        stops = [t for t, line in bench.table_sim.command_log if line == ":Mode:Off 1"]
        assert stops and stops[-1] - asked["t"] <= 0.2
        assert end.table_safe
        assert_safe_at_the_end(bench, plan)


def test_a_record_cut_short_keeps_what_it_has(tmp_path):
    plan = plan_of("  - record: {duration_s: 100, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        engine = bench.make_engine(plan)

        def ask():
            with bench.clock.participant("operator"):
                bench.clock.sleep(30.0)
                engine.request_stop("SIGTERM: asked to terminate")

        th = threading.Thread(target=ask)
        th.start()
        end = engine.run()
        th.join(5)
        bench.writer.close(end.status.value, end.reason)
        assert end.status == EndStatus.INTERRUPTED
        (seg,) = bench.engine.segments
        assert seg.label == "level" and 30.0 - 1e-9 <= seg.t_end_s - seg.t_start_s <= 30.2
        assert abs(seg.n_samples - 133 * (seg.t_end_s - seg.t_start_s)) <= 2


def test_a_second_stop_request_cuts_the_wait_for_the_records_last_sample(tmp_path):
    """Polled at 0.2 Hz, a first request 32 s into the record (2 s after a sample) leaves it waiting up to
    SEGMENT_TAIL_S (1 s) for a sample 5 s away; a second one 0.3 s later ends that wait: the
    safe stop follows it within 0.2 s, not the 1 s wait."""
    text = "\n".join(HEAD[:4] + ["  - imu: {mode: polled, rate_hz: 0.2}",
                                 "  - record: {duration_s: 100, label: level}",
                                 "  - servo: off"]) + "\n"
    plan = compile_plan_text(text, STATION)
    with SimulatedBench(tmp_path) as bench:
        engine = bench.make_engine(plan)
        asked = []

        def ask_twice():
            with bench.clock.participant("operator"):
                bench.clock.sleep(32.0)
                asked.append(bench.clock.now())
                engine.request_stop("operator interrupt (Ctrl-C)")
                bench.clock.sleep(0.3)
                asked.append(bench.clock.now())
                engine.request_stop("operator interrupt (Ctrl-C) twice: straight to the safe state")

        th = threading.Thread(target=ask_twice)
        th.start()
        end = engine.run()
        th.join(5)
        assert end.status == EndStatus.INTERRUPTED and "twice" in end.reason
        stops = [t for t, line in bench.table_sim.command_log if line == ":Mode:Off 1"]
        assert len(asked) == 2 and stops and 0 <= stops[-1] - asked[1] <= 0.2
        assert end.table_safe
        assert_safe_at_the_end(bench, plan)


@pytest.mark.parametrize("fault", ["interlock_fault_at_s", "velocity_trip_at_s"])
def test_a_table_fault_aborts_and_leaves_the_table_safe(tmp_path, fault):
    plan = plan_of("  - record: {duration_s: 60, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path, table_faults=TableFaults(**{fault: 25.0, "axis": "middle"})) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.ABORTED and "middle axis" in end.reason
        assert end.table_safe
        assert_safe_at_the_end(bench, plan)


def test_a_silent_imu_aborts_within_its_link_timeout(tmp_path):
    plan = plan_of("  - record: {duration_s: 60, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path, imu_faults=ImuFaults(link_loss_at_s=20.0)) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.ABORTED and "IMU link lost" in end.reason
        stop_t = [t for t, line in bench.table_sim.command_log if line == ":Mode:Off 1"][-1]
        assert stop_t - 20.0 <= 0.25 + 0.1 + 1e-9     # link timeout + one telemetry period
        assert end.table_safe


def test_a_refused_stop_is_tried_again_until_it_is_confirmed(tmp_path):
    """Nobody gives up: with no guardian to hand the table to, the engine itself tries the stop
    again, with a growing pause, for as long as the controller refuses (here 40 s of clock
    time), saying so each time, and ends only once the read-back confirms it."""
    plan = plan_of("  - record: {duration_s: 5, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path, table_faults=TableFaults(
            refuse_stop="interlock", axis="inner", refuse_stop_until_s=40.0)) as bench:
        end = bench.run(plan)
        assert end.table_safe and end.safe_stop.attempts > 2
        stops = [t for t, line in bench.table_sim.command_log if line == ":Int:Open 3"]
        assert stops[-1] >= 40.0 and len(stops) == end.safe_stop.attempts
        # each try sends the sequence twice at once; between tries the pause grows, not away
        gaps = [b - a for a, b in zip(stops, stops[1:]) if b - a > 1e-9]
        assert all(b >= a - 1e-9 for a, b in zip(gaps, gaps[1:])) and max(gaps) <= 5.0 + 1e-6, gaps
        refused = [e for e in events(bench) if "TABLE NOT CONFIRMED SAFE" in e.message]
        assert len(refused) >= len(gaps)              # said at every try that failed


def test_a_table_found_live_is_made_safe_before_anything_else(tmp_path):
    plan = plan_of("  - record: {duration_s: 2, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        # someone left the outer axis turning at 6 deg/s
        for line in (":Int:Close 1", ":Dem:Rate 1,6;:Mode:Rate 1"):
            assert bench.table_sim.controller.execute(line)[1] == 0
        bench.table_sim.command_log.clear()
        end = bench.run(plan)
        assert end.status == EndStatus.COMPLETED and "outer axis interlock close" in end.found_live
        cmds = bench.commands()
        assert cmds[:len(plan.safe_stop_acl)] == list(plan.safe_stop_acl)   # first thing
        assert cmds[len(plan.safe_stop_acl):] == plan.command_lines()
        assert any("found the table live" in e.message for e in events(bench))


def test_a_controller_that_does_not_hold_the_limits_is_refused_before_any_motion(tmp_path):
    # the lab narrows the middle axis; the controller silently ignores that one limit line, so
    # it would still let the axis ramp at its factory 366 deg/s^2
    station = load_station_text("table:\n  axes:\n    middle: {number: 2, max_rate_dps: 100, "
                                "max_accel_dps2: 50}\n")
    plan = plan_of("  - record: {duration_s: 2, label: level}", "  - servo: off", station=station)
    with SimulatedBench(tmp_path, station=station,
                        table_options={"ignored_commands": (r":Limit 2,R,.*",)}) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.ABORTED and "refusing to move" in end.reason
        assert "middle" in end.reason
        moved = [c for c in bench.commands() if ":Int:Close" in c or ":Mode:Pos" in c]
        assert moved == [] and end.table_safe


def test_a_failed_check_aborts_with_its_message(tmp_path):
    plan = plan_of("  - record: {duration_s: 5, label: level}",
                   "  - check: {temperature_max_c: 0}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.ABORTED and "check failed" in end.reason
        assert "temperature" in end.reason and end.table_safe


@pytest.mark.parametrize("check, failing", [
    # 1 % of the bytes lost takes about 1 - 0.99^18 = 17 % of the 18-byte packets with it:
    # far above a 5 % limit, far below a 60 % one; every lost packet is also a counter gap.
    ("{packet_loss_max: 0.05}", "packet loss"),
    ("{packet_loss_max: 0.6, timing_faults_max: 0}", "timing faults"),
])
def test_each_data_quality_gate_fails_the_check_on_its_own(tmp_path, check, failing):
    plan = plan_of("  - record: {duration_s: 5, label: level}", f"  - check: {check}",
                   "  - servo: off")
    with SimulatedBench(tmp_path, imu_faults=ImuFaults(drop_byte_rate=0.01)) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.ABORTED and "check failed" in end.reason, end.reason
        assert failing in end.reason and end.table_safe
        seg = bench.engine.segments[-1]
        loss = seg.missing_samples / seg.expected_samples
        assert 0.10 < loss < 0.25, loss          # the premise of both rows: about 17 %
        assert bench.engine.recorder.timing.faults > 0


def test_a_failing_session_write_stops_the_run(tmp_path):
    plan = plan_of("  - record: {duration_s: 60, label: level}", "  - servo: off")
    with SimulatedBench(tmp_path) as bench:
        engine = bench.make_engine(plan)
        real = bench.writer.append_imu
        calls = []

        def full_disk(*a, **k):
            calls.append(1)
            if len(calls) > 50:
                raise OSError(28, "No space left on device")
            return real(*a, **k)

        bench.writer.append_imu = full_disk
        end = engine.run()
        assert end.status == EndStatus.ABORTED and "No space left" in end.reason
        assert end.table_safe


def test_a_limited_axis_turns_inside_its_limits(tmp_path):
    station = load_station_text("table:\n  axes:\n    middle: {number: 2, max_rate_dps: 750, "
                                "max_accel_dps2: 366.693, position_min_deg: -90, "
                                "position_max_deg: 90}\n")
    plan = plan_of("  - rate: {axis: middle, rate_dps: 1, allow_limited_axis: true}",
                   "  - record: {duration_s: 40, label: tilt}", "  - stop: all",
                   "  - servo: off", station=station)
    (exc,) = plan.excursions
    with SimulatedBench(tmp_path, station=station) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.COMPLETED
        assert bench.commands() == plan.command_lines()
        assert ":Limit:HighPosition 2,90" in plan.start_acl
        t = np.linspace(0.0, bench.clock.now(), 4000)
        pos, _, _ = bench.table_sim.gimbal("middle").state(t)
        assert pos.max() <= exc.high_deg and pos.min() >= exc.low_deg
