"""Procedure + station -> plan: durations, commands, table state and every semantic error."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from labkit.core.errors import ConfigError
from labkit.core.angles import wrap_deg
from labkit.procedure.plan import compile_plan, compile_plan_text, format_plan, move_time_s
from labkit.procedure.steps import Reference
from labkit.core.station import default_station, load_station_text

ROOT = Path(__file__).resolve().parents[1]
PROC = ROOT / "procedures"
MARK = "#<-"
STATION = default_station()


def marked_line(text: str) -> int:
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if MARK in line]
    assert len(hits) == 1
    return hits[0]


def triangle_or_trapezoid_s(d_deg, v_dps, a_dps2):
    """Independent form: accelerate to the peak, cruise what is left, brake."""
    v_peak = min(v_dps, math.sqrt(a_dps2 * d_deg))
    d_ramps = v_peak ** 2 / a_dps2
    return 2 * v_peak / a_dps2 + (d_deg - d_ramps) / v_dps


def unknown_start_move_s(station):
    """Moves from an unknown angle are timed for half a turn on continuous axes."""
    return max(triangle_or_trapezoid_s(180.0, station.axis(a).max_rate_dps,
                                       station.axis(a).max_accel_dps2)
               for a in ("outer", "middle", "inner"))


# ------------------------------------------------------------------------------ profiles

@settings(max_examples=80, deadline=None)
@given(st.floats(0, 5000), st.floats(1, 1000), st.floats(1, 1000))
def test_move_time_matches_profile_kinematics(d, v, a):
    t = move_time_s(d, v, a)
    assert t == pytest.approx(triangle_or_trapezoid_s(d, v, a), rel=1e-9, abs=1e-12)
    assert t >= d / v - 1e-12                       # never faster than cruising all the way
    assert t >= 2 * math.sqrt(d / a) - 1e-9         # nor than a bang-bang triangle
    assert move_time_s(-d, v, a) == t


def test_wrap():
    assert wrap_deg(186.0) == pytest.approx(-174.0)
    assert wrap_deg(-180.0) == -180.0 and wrap_deg(180.0) == -180.0 and wrap_deg(359.5) == -0.5


# ------------------------------------------------------------------------------ shipped

START = ["*CLS", ":Util:Lock ON", ":Util:Form Float", ":Int:Reset", ":Mode:Off 1;Off 2;Off 3",
         ":Limit 1,P,500,275.02", ":Limit 1,R,500,275.02", ":Limit 1,A,500,275.02",
         ":Limit 1,S,500,275.02", ":Limit 1,T,500,275.02", ":Limit 1,O,500,275.02",
         ":Limit 2,P,750,366.693", ":Limit 2,R,750,366.693", ":Limit 2,A,750,366.693",
         ":Limit 2,S,750,366.693", ":Limit 2,T,750,366.693", ":Limit 2,O,750,366.693",
         ":Limit 3,P,1000,859.437", ":Limit 3,R,1000,859.437", ":Limit 3,A,1000,859.437",
         ":Limit 3,S,1000,859.437", ":Limit 3,T,1000,859.437", ":Limit 3,O,1000,859.437"]
SAFE_STOP = [":Mode:Off 1", ":Mode:Off 2", ":Mode:Off 3", ":Int:Open 1", ":Int:Open 2",
             ":Int:Open 3", ":Util:Lock OFF"]
SERVO_ON = (":Mode:Off 1;Off 2;Off 3", ":Int:Close 1;Close 2;Close 3")
SERVO_OFF = (":Mode:Off 1;Off 2;Off 3", ":Int:Open 1;Open 2;Open 3")


@pytest.mark.parametrize("name, imu_mode, rate_hz, record_s", [
    ("static_20hz", "polled", 20.0, 600.0), ("static_133hz", "continuous", 133.0, 600.0)])
def test_static_procedures(name, imu_mode, rate_hz, record_s):
    plan = compile_plan(str(PROC / f"{name}.yaml"), STATION)
    assert plan.name == name and (plan.imu_mode, plan.imu_rate_hz) == (imu_mode, rate_hz)
    assert [s.kind for s in plan.steps] == ["servo", "position", "imu", "warmup", "record",
                                            "check", "servo"]
    assert [s.index for s in plan.steps] == list(range(7))
    text = (PROC / f"{name}.yaml").read_text().splitlines()
    for s in plan.steps:                             # each step's line is its `- kind:` line
        assert text[s.line - 1].lstrip().startswith(f"- {s.kind}:")
    servo_on, pos, imu, warm, rec, check, servo_off = plan.steps
    assert (servo_on.axes, servo_on.on, servo_on.acl) == (("outer", "middle", "inner"), True, SERVO_ON)
    assert pos.targets_deg == (("outer", 0), ("middle", 0), ("inner", 0))
    assert pos.acl == (":Dem:Pos 1,0;Pos 2,0;Pos 3,0;:Mode:Pos 1;Pos 2;Pos 3",)
    assert servo_off.acl == SERVO_OFF
    assert pos.expected_s == pytest.approx(unknown_start_move_s(STATION))
    assert pos.worst_s == pytest.approx(1.5 * pos.expected_s + 5.0)
    assert (imu.mode, imu.rate_hz) == (imu_mode, rate_hz)
    assert imu.imu == ("scaled", "continuous" if imu_mode == "continuous" else "polled")
    assert warm.duration_s == 30 and warm.expected_s == 30 and warm.worst_s == 31
    assert (rec.duration_s, rec.label) == (record_s, "static")
    assert rec.reference == Reference("static", (0, 0, 0), (0.0, 0.0, 0.0))
    assert check.packet_loss_max == 0.001 and check.applies_to == "static"
    assert plan.total_duration_s == pytest.approx(30 + record_s + unknown_start_move_s(STATION))
    assert list(plan.start_acl) == START and list(plan.safe_stop_acl) == SAFE_STOP
    # every line a completed run sends, in order: exactly these and nothing else
    assert plan.command_lines() == START + [*SERVO_ON, pos.acl[0], *SERVO_OFF] + SAFE_STOP


def test_yaw_rate_procedure_tracks_the_turning_table():
    plan = compile_plan(str(PROC / "yaw_rate_6dps.yaml"), STATION)
    kinds = [s.kind for s in plan.steps]
    assert kinds == ["servo", "position", "imu", "rate", "warmup", "record", "check", "stop", "servo"]
    assert (plan.imu_mode, plan.imu_rate_hz) == ("polled", 20.0)
    by = {s.kind: s for s in plan.steps}
    a = STATION.axis("outer").max_accel_dps2
    rate = by["rate"]
    assert (rate.axis, rate.rate_dps, rate.accel_dps2) == ("outer", 6.0, a)
    assert rate.acl == (":Dem:Rate 1,6;:Mode:Rate 1",)       # the station's ramp: no limit line
    ramp = 6.0 / a
    assert rate.expected_s == pytest.approx(ramp + rate.settle_s)
    # Record starts after the ramp (6^2/2a of travel), the 1 s settle at 6 deg/s and 30 s of
    # warm-up at 6 deg/s.
    yaw0 = wrap_deg(6.0 + 36.0 / (2 * a) + 6.0 * (1.0 + 30.0))
    rec = by["record"]
    assert rec.reference.kind == "rate" and rec.reference.rate_dps == (6.0, 0.0, 0.0)
    assert rec.reference.attitude_deg[0] == pytest.approx(yaw0)
    assert rec.reference.attitude_deg[1:] == (0, 0)
    assert (by["check"].rate_steady_axis, by["check"].rate_steady_tolerance_dps) == ("outer", 0.01)
    assert by["check"].reference.rate_of("outer") == 6.0
    assert by["stop"].expected_s == pytest.approx(6.0 / a)
    assert by["stop"].acl == (":Mode:Off 1;Off 2;Off 3",)
    expected = unknown_start_move_s(STATION) + 30 + 300 + 2 * 6.0 / a + rate.settle_s
    assert plan.total_duration_s == pytest.approx(expected)


@pytest.mark.parametrize("name", ["static_20hz", "static_133hz", "yaw_rate_6dps"])
def test_format_plan_shows_every_line_the_run_sends(name):
    path = PROC / f"{name}.yaml"
    plan = compile_plan(str(path), STATION)
    text = format_plan(plan)
    assert name in text and str(path) in text and plan.procedure_sha256[:12] in text
    shown = [line.strip()[len("ACL "):] for line in text.splitlines()
             if line.strip().startswith("ACL ") and "(read back)" not in line]
    assert shown == plan.command_lines()
    for s in plan.steps:
        assert f"line {s.line}" in text and s.description in text
        assert f"at most {s.worst_s:.2f} s" in text
    assert f"({plan.total_duration_s:.1f} s)" in text
    assert "safe stop" in text


def test_axis_numbers_come_from_the_station():
    swapped = load_station_text(
        "table:\n  axes:\n    outer: {number: 3, max_rate_dps: 500, max_accel_dps2: 275}\n"
        "    middle: {number: 2, max_rate_dps: 750, max_accel_dps2: 366}\n"
        "    inner: {number: 1, max_rate_dps: 1000, max_accel_dps2: 859}\n")
    plan = compile_plan(str(PROC / "yaw_rate_6dps.yaml"), swapped)
    rate = next(s for s in plan.steps if s.kind == "rate")
    assert rate.acl == (":Dem:Rate 3,6;:Mode:Rate 3",)
    assert ":Limit 3,R,500,275" in plan.start_acl and ":Limit 1,R,1000,859" in plan.start_acl


def test_the_legacy_limit_form_and_mode_words_are_the_stations_choice():
    st = load_station_text("table:\n  limit_form: {style: legacy, mode_names: words, "
                           "modes: [P, R, O]}\n")
    plan = compile_plan_text(text_of("  - rate: {axis: outer, rate_dps: 6, accel_dps2: 2}",
                                     "  - stop: all"), st)
    assert plan.start_acl[5:11] == (":Limit:Rate position,1,500", ":Limit:Acceleration position,1,275.02",
                                    ":Limit:Rate rate,1,500", ":Limit:Acceleration rate,1,275.02",
                                    ":Limit:Rate off,1,500", ":Limit:Acceleration off,1,275.02")
    assert plan.steps[3].acl == (":Limit:Rate rate,1,500", ":Limit:Acceleration rate,1,2",
                                 ":Dem:Rate 1,6;:Mode:Rate 1")


# ------------------------------------------------------------------------------ state tracking

HEAD = ["name: t", "steps:", "  - servo: on", "  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}",
        "  - imu: {mode: continuous}"]


def text_of(*lines: str) -> str:
    return "\n".join(HEAD + list(lines)) + "\n"


def test_moves_from_a_known_angle_take_the_short_way():
    plan = compile_plan_text(text_of("  - position: {outer_deg: 350, middle_deg: 90}",
                                     "  - position: {outer_deg: 10}"), STATION)
    p1, p2 = plan.steps[3], plan.steps[4]
    outer, middle = STATION.axis("outer"), STATION.axis("middle")
    assert p1.expected_s == pytest.approx(max(
        triangle_or_trapezoid_s(10, outer.max_rate_dps, outer.max_accel_dps2),
        triangle_or_trapezoid_s(90, middle.max_rate_dps, middle.max_accel_dps2)))
    assert p2.expected_s == pytest.approx(
        triangle_or_trapezoid_s(20, outer.max_rate_dps, outer.max_accel_dps2))


def test_a_rate_step_with_its_own_ramp_sends_the_limit_then_restores_the_station_s():
    a = STATION.axis("outer").max_accel_dps2
    plan = compile_plan_text(text_of("  - rate: {axis: outer, rate_dps: 10, accel_dps2: 5}",
                                     "  - wait: {duration_s: 7}",
                                     "  - stop: {axes: [outer]}",
                                     "  - record: {duration_s: 1, label: after}",
                                     "  - rate: {axis: outer, rate_dps: 20}",
                                     "  - stop: all",
                                     "  - servo: off"), STATION)
    rate, wait, stop, rec, rate2 = plan.steps[3:8]
    assert rate.acl == (":Limit 1,R,500,5", ":Dem:Rate 1,10;:Mode:Rate 1")
    assert rate2.acl == (":Limit 1,R,500,275.02", ":Dem:Rate 1,20;:Mode:Rate 1")
    assert rate.expected_s == pytest.approx(10 / 5 + 1.0)
    # ramp at 5 deg/s^2 (10 deg), 1 s settle + 7 s wait at 10 deg/s (80 deg), brake at the
    # station limit (10^2 / 2a)
    travel = 10.0 + 80.0 + 100.0 / (2 * a)
    assert stop.expected_s == pytest.approx(10 / a)
    assert rec.reference.kind == "static"
    assert rec.reference.attitude_deg[0] == pytest.approx(wrap_deg(travel))


def test_servo_off_brakes_a_turning_axis():
    a = STATION.axis("outer").max_accel_dps2
    plan = compile_plan_text(text_of("  - rate: {axis: outer, rate_dps: 100}",
                                     "  - servo: off"), STATION)
    assert plan.steps[-1].expected_s == pytest.approx(100 / a)


def test_procedure_without_imu_step():
    plan = compile_plan_text("name: t\nsteps:\n  - servo: on\n  - position: {outer_deg: 5}\n"
                             "  - servo: off\n", STATION)
    assert plan.imu_mode == "none" and plan.imu_rate_hz == STATION.imu.native_rate_hz
    assert "IMU not used" in format_plan(plan)


LIMITED = load_station_text(
    "table:\n  axes:\n    middle: {number: 2, max_rate_dps: 750, max_accel_dps2: 366.693,\n"
    "             position_min_deg: -90, position_max_deg: 90}\n")


def worst_case_reach_deg(rate_dps, steps_worst_s, accel_dps2, latency_s=0.5):
    """Independent form of the bound: the axis turns at its rate through every step at that
    step's worst case, then a stop needs latency_s to arrive and brakes at the off limit."""
    return rate_dps * (sum(steps_worst_s) + latency_s) + rate_dps ** 2 / (2 * accel_dps2)


def test_limited_axis_may_turn_when_allowed_and_its_worst_case_stays_inside():
    plan = compile_plan_text(text_of(
        "  - rate: {axis: middle, rate_dps: 1, allow_limited_axis: true}",
        "  - record: {duration_s: 40, label: tilt}",
        "  - stop: all"), LIMITED)
    rate, rec, stop = plan.steps[3:6]
    a = LIMITED.axis("middle").max_accel_dps2
    assert rec.reference.attitude_deg[1] == pytest.approx(1 / (2 * a) + 1.0)
    (exc,) = plan.excursions
    assert exc.axis == "middle" and (exc.limit_low_deg, exc.limit_high_deg) == (-90, 90)
    assert exc.high_deg == pytest.approx(worst_case_reach_deg(1.0, [rate.worst_s, rec.worst_s,
                                                                    stop.worst_s], a))
    assert exc.high_deg < 90 and "worst-case excursion of the middle axis" in format_plan(plan)


def test_a_limited_axis_whose_worst_case_leaves_its_limits_is_refused_with_the_bound():
    text = text_of("  - rate: {axis: middle, rate_dps: 1.6, allow_limited_axis: true}",
                   "  - warmup: {duration_s: 20}",
                   "  - record: {duration_s: 20, label: a}  #<-", "  - stop: all")
    # nominal: 1.6 deg/s x (1 + 20 + 20) s = 66 deg, inside 90; worst case adds each step's
    # timeout: (6.0 + 21 + 21 + 0.5) x 1.6 = 77.6 deg by the end of the record, still inside
    a = LIMITED.axis("middle").max_accel_dps2
    ok = compile_plan_text(text, LIMITED)
    far = worst_case_reach_deg(1.6, [s.worst_s for s in ok.steps[3:7]], a)
    assert far < 90
    tight = text.replace("duration_s: 20, label: a", "duration_s: 40, label: a")
    with pytest.raises(ConfigError) as e:
        compile_plan_text(tight, LIMITED)
    assert e.value.field == "steps[5]" and "could reach" in e.value.message
    assert "beyond its limit 90 deg" in e.value.message


@pytest.mark.parametrize("sign", [1, -1])
def test_a_limited_axis_turning_either_way_is_held_inside_its_limits(sign):
    """The bound on the side the axis turns towards: at -1.6 deg/s the low limit, as the high
    one at +1.6 (the same procedure, mirrored)."""
    text = text_of(f"  - rate: {{axis: middle, rate_dps: {sign * 1.6}, allow_limited_axis: true}}",
                   "  - warmup: {duration_s: 20}",
                   "  - record: {duration_s: 40, label: a}  #<-", "  - stop: all")
    with pytest.raises(ConfigError) as e:
        compile_plan_text(text, LIMITED)
    assert e.value.field == "steps[5]" and f"beyond its limit {sign * 90} deg" in e.value.message
    ok = compile_plan_text(text.replace("duration_s: 40, label: a", "duration_s: 20, label: a"),
                           LIMITED)
    (exc,) = ok.excursions
    a = LIMITED.axis("middle").max_accel_dps2
    far = worst_case_reach_deg(1.6, [s.worst_s for s in ok.steps[3:7]], a)
    reach = exc.high_deg if sign > 0 else -exc.low_deg
    assert reach == pytest.approx(far)


def test_the_plan_tells_the_monitor_what_each_step_allows():
    """Each step's allowance (labkit.instruments.monitor): the ramp's rates and acceleration,
    the record at its rate, the limited axis inside its worst case while it turns."""
    plan = compile_plan_text(text_of(
        "  - rate: {axis: middle, rate_dps: -1, accel_dps2: 2, allow_limited_axis: true}",
        "  - record: {duration_s: 40, label: tilt}",
        "  - stop: all", "  - servo: off"), LIMITED)
    start, servo, move, imu, ramp, rec, stop, off = plan.expectations
    assert not any(e.closed_ok for e in start.axes.values())
    assert all(e.closed_ok and not e.closed_required for e in servo.axes.values())
    m = ramp.axes["middle"]
    assert (m.rate_lo_dps, m.rate_hi_dps, m.accel_max_dps2) == (-1.0, 0.0, 2.0)
    (exc,) = plan.excursions
    assert (m.pos_lo_deg, m.pos_hi_deg) == (exc.low_deg, exc.high_deg)
    r = rec.axes["middle"]
    assert (r.rate_lo_dps, r.rate_hi_dps, r.accel_max_dps2) == (-1.0, -1.0, 0.0)
    assert r.closed_required and rec.axes["outer"].rate_hi_dps == 0.0
    assert stop.axes["middle"].rate_lo_dps == -1.0 and stop.axes["middle"].rate_hi_dps == 0.0
    assert off.axes["middle"].closed_ok and not off.axes["middle"].closed_required
    assert plan.expectation(rec.index) is rec and plan.expectation(-1) is start
    assert m.brake_dps2 == 366.693 and rec.axes["outer"].brake_dps2 == 0.0   # the station's


def test_the_monitor_stops_a_limited_axis_that_could_not_stop_inside():
    """Braked at a from rate v, an axis comes to rest v^2 / 2a further on: at 80 deg, turning
    at 20 deg/s toward a 90 deg limit, braking at 10 deg/s^2 it rests at 100 deg (stop now),
    at 100 deg/s^2 at 82 deg (nothing to say); turning away, nothing either."""
    from labkit.instruments.monitor import AxisExpect, AxisRead, StepExpect, check

    def said(brake, rate, at=80.0):
        e = StepExpect(0, "step", {"middle": AxisExpect(True, False, -30, 30, 0.0, -90.0, 90.0,
                                                        brake_dps2=brake)})
        return check(e, 1.0, {"middle": AxisRead(at, rate, "close")})

    assert said(10.0, 20.0) and "cannot stop before 100.000 deg" in said(10.0, 20.0)[0]
    assert said(100.0, 20.0) == [] and said(10.0, -20.0) == []
    assert said(10.0, -20.0, at=-80.0) and said(0.0, 20.0) == []


# ------------------------------------------------------------------------------ errors

BAD_PLANS = [
    # envelope, at the line of the offending value
    (STATION, text_of("  - rate:", "      axis: outer", "      rate_dps: 600  #<-", "  - stop: all"),
     "steps[3].rate.rate_dps", "exceeds the limit 500"),
    (STATION, text_of("  - rate:", "      axis: inner", "      rate_dps: -1000.5  #<-"),
     "steps[3].rate.rate_dps", "limit 1000"),
    (STATION, text_of("  - rate:", "      axis: outer", "      rate_dps: 6",
                      "      accel_dps2: 300  #<-", "  - stop: all"),
     "steps[3].rate.accel_dps2", "acceleration"),
    (LIMITED, text_of("  - position:", "      outer_deg: 10", "      middle_deg: 95  #<-"),
     "steps[3].position.middle_deg", "above the limit 90"),
    (LIMITED, text_of("  - position: {middle_deg: -120}  #<-"),
     "steps[3].position.middle_deg", "below the limit -90"),
    (LIMITED, text_of("  - rate: {axis: middle, rate_dps: 1}  #<-", "  - stop: all"),
     "steps[3].rate.axis", "allow_limited_axis"),
    (LIMITED, text_of("  - rate: {axis: middle, rate_dps: 1, allow_limited_axis: true}",
                      "  - warmup: {duration_s: 30}",
                      "  - record: {duration_s: 100, label: a}  #<-", "  - stop: all"),
     "steps[5]", "beyond its limit 90 deg"),
    (STATION, text_of("  - rate: {axis: outer, rate_dps: 0}  #<-"), "steps[3].rate.rate_dps", "stop"),
    # table state
    ("name: t\nsteps:\n  - position: {outer_deg: 0}  #<-\n", "steps[0].position.outer_deg",
     "servo is off"),
    (STATION, text_of("  - servo: {state: off, axes: [inner]}",
                      "  - rate: {axis: inner, rate_dps: 5}  #<-"), "steps[4].rate.axis", "servo is off"),
    (STATION, text_of("  - rate: {axis: outer, rate_dps: 6}",
                      "  - position: {middle_deg: 5, outer_deg: 0}  #<-", "  - stop: all"),
     "steps[4].position.outer_deg", "add `stop`"),
    (STATION, text_of("  - rate: {axis: outer, rate_dps: 6}  #<-", "  - record: {duration_s: 5, label: a}"),
     "steps[3].rate", "ends with the outer axis turning"),
    # IMU and records
    ("name: t\nsteps:\n  - servo: on\n  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}\n"
     "  - record: {duration_s: 5, label: a}  #<-\n", "steps[2].record", "IMU is not configured"),
    ("name: t\nsteps:\n  - servo: on\n  - position: {outer_deg: 0, inner_deg: 0}\n"
     "  - imu: {mode: continuous}\n  - record: {duration_s: 5, label: a}  #<-\n",
     "steps[3]", "middle angle is not known"),
    (STATION, text_of("  - record: {duration_s: 5, label: a}",
                      "  - record: {duration_s: 5, label: a}  #<-"), "steps[4].record.label", "already used"),
    (STATION, text_of("  - imu: {mode: polled, rate_hz: 20}  #<-"), "steps[3].imu",
     "configured continuous at 133 Hz"),
    ("name: t\nsteps:\n  - imu: {mode: polled, rate_hz: 200}  #<-\n", "steps[0].imu.rate_hz",
     "faster than"),
    ("name: t\nsteps:\n  - imu: {mode: continuous, rate_hz: 20}  #<-\n", "steps[0].imu.rate_hz",
     "native 133 Hz"),
    (load_station_text("imu: {baudrate: 9600}\n"),
     "name: t\nsteps:\n  - imu: {mode: continuous}  #<-\n", "steps[0].imu.mode", "9600 baud"),
    ("name: t\nsteps:\n  - check: {packet_loss_max: 0.01}  #<-\n", "steps[0].check", "after a `record`"),
    (STATION, text_of("  - check: {rate_steady: {axis: outer, tolerance_dps: 0.1}}  #<-"),
     "steps[3].check.rate_steady.axis", "not in rate mode"),
    # schema errors come through compile_plan too
    (STATION, text_of("  - record: {duration_s: .nan, label: a}  #<-"), "steps[3].record.duration_s",
     "finite"),
]


@pytest.mark.parametrize("station, text, field, message",
                         [c if len(c) == 4 else (STATION,) + c for c in BAD_PLANS])
def test_bad_plans_point_at_file_line_field(tmp_path, station, text, field, message):
    path = tmp_path / "proc.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        compile_plan(str(path), station)
    err = e.value
    assert (err.file, err.line, err.field) == (str(path), marked_line(text), field), str(err)
    assert message in err.message, str(err)


def test_the_monitor_flags_a_held_rate_that_is_not_the_plans():
    """Another client's gentle ramp (within the noise allowance between two reads) ends at a
    rate the plan does not command: the rate itself is what is checked, not only its change."""
    from labkit.instruments.monitor import RATE_TOL_DPS, AxisExpect, AxisRead, StepExpect, check

    e = StepExpect(5, "step 6 (record)", {"outer": AxisExpect(True, True, 6.0, 6.0, 0.0)})
    off = 6.0 + RATE_TOL_DPS + 0.2 * 6.0        # well outside 0.5 deg/s + 2 %
    before = (0.9, {"outer": AxisRead(10.0, off, "close")}, 0.0)
    said = check(e, 1.0, {"outer": AxisRead(10.8, off, "close")}, before)
    assert len(said) == 1 and f"turning at {off:+.3f} deg/s" in said[0], said
    assert check(e, 1.0, {"outer": AxisRead(10.8, 6.2, "close")},
                 (0.9, {"outer": AxisRead(10.0, 6.2, "close")}, 0.0)) == []
