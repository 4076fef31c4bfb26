"""Station limits programmed into the simulated controller over TCP (pyvisa-py) by the lines a
plan's start sends, read back, and enforced by the controller itself whatever is sent later.
Time is a stepped clock: it moves only when the test or the driver sleeps, so no result depends
on machine load."""
import math
import socket
import struct

import numpy as np
import pytest

from labkit.core.axes import AxisLimits
from labkit.core.errors import TableError
from labkit.core.station import LimitForm
from labkit.instruments.acutrol import Acl3000
from labkit.instruments.protocols import AxisState
from labkit.sim.acutrol import TableSimulator
from labkit.sim.world import World

# What the table can do (the simulator's factory limits); the middle axis has hard stops.
FACTORY = {"outer": AxisLimits(number=1, max_rate_dps=500.0, max_accel_dps2=275.02),
           "middle": AxisLimits(number=2, max_rate_dps=750.0, max_accel_dps2=366.693,
                                position_min_deg=-120.0, position_max_deg=120.0),
           "inner": AxisLimits(number=3, max_rate_dps=1000.0, max_accel_dps2=859.437)}
# What the station allows.
STATION = {"outer": AxisLimits(number=1, max_rate_dps=100.0, max_accel_dps2=200.0),
           "middle": AxisLimits(number=2, max_rate_dps=60.0, max_accel_dps2=100.0,
                                position_min_deg=-90.0, position_max_deg=90.0),
           "inner": AxisLimits(number=3, max_rate_dps=300.0, max_accel_dps2=500.0)}
FORMS = {"combined-letters": LimitForm(), "combined-words": LimitForm(mode_names="words"),
         "legacy-letters": LimitForm(style="legacy"),
         "legacy-words": LimitForm(style="legacy", mode_names="words")}
# the line that sets the middle axis's rate-mode rate limit, in each form
MIDDLE_R_RATE = {"combined-letters": r":Limit 2,R,.*", "combined-words": r":Limit 2,rate,.*",
                 "legacy-letters": r":Limit:Rate R,2,.*", "legacy-words": r":Limit:Rate rate,2,.*"}


from labkit.testing import StepClock, TableMoves  # noqa: E402

SteppedClock = StepClock

def rig(form=None, **sim_options):
    form = LimitForm() if form is None else form
    world = World(clock=SteppedClock())
    sim = TableSimulator(world, axes=FACTORY, **sim_options)
    drv = Acl3000(sim.start(), axes=STATION, clock=world.clock, limit_form=form, poll_s=0.05)
    drv.open()
    return world, sim, drv, TableMoves(drv)


def raw(sim, line: str) -> tuple[int, str]:
    """One line on a second, plain TCP connection: what any client could send."""
    with socket.create_connection(("127.0.0.1", sim.port), timeout=2.0) as s:
        s.sendall(line.encode() + b"\n")
        code, n = struct.unpack("<iI", s.recv(8, socket.MSG_WAITALL))
        return code, s.recv(n, socket.MSG_WAITALL).decode()


@pytest.mark.parametrize("name", list(FORMS))
def test_the_start_s_limit_lines_are_held_and_read_back(name):
    world, sim, drv, moves = rig(FORMS[name])
    try:
        moves.limits(STATION)
        rb = drv.read_limits()
        assert rb.matches and len(rb.queries) == 3
        for axis, lim in STATION.items():           # the controller's own state, not the reply
            g = sim.gimbal(axis)
            for m in "PRASTO":
                assert ((g.limits[m].rate_dps, g.limits[m].accel_dps2)
                        == (lim.max_rate_dps, lim.max_accel_dps2))
        assert (sim.gimbal("middle").position_min_deg, sim.gimbal("middle").position_max_deg) == (-90, 90)
        assert sim.gimbal("outer").continuous
        again = drv.read_limits()
        assert again.matches and again.axes == rb.axes
        assert again.axes["middle"].modes["R"].rate_dps == 60.0
    finally:
        drv.close()
        sim.stop()


@pytest.mark.parametrize("name", list(FORMS))
def test_a_silently_ignored_limit_line_is_named_by_the_read_back(name):
    """What a run refuses to move on (tests/test_engine.py), named value by value."""
    world, sim, drv, moves = rig(FORMS[name], ignored_commands=(MIDDLE_R_RATE[name],))
    try:
        moves.limits(STATION)
        bad = drv.read_limits().mismatches
        assert "middle axis (2) mode R rate: sent 60 deg/s, controller holds 750 deg/s" in bad
        # only that line's values: the combined line also carries the acceleration
        assert len(bad) == (2 if name.startswith("combined") else 1)
        if name.startswith("combined"):
            assert ("middle axis (2) mode R acceleration: sent 100 deg/s^2, "
                    "controller holds 366.693 deg/s^2") in bad
    finally:
        drv.close()
        sim.stop()


def peak(world, axis, t0, t1):
    _, v, a = world.gimbals[axis].state(np.linspace(t0, t1, 20001))
    return np.abs(v).max(), np.abs(a).max()


def test_without_the_limit_lines_the_factory_profile_exceeds_the_station():
    """The defect: a station limit the controller was never told does not bound its profile."""
    world, sim, drv, moves = rig()
    try:
        moves.servo("outer")
        t0 = world.clock.now()
        moves.move_to({"outer": 179.0})
        drv.wait_in_position(["outer"], timeout_s=30.0)
        v_max, _ = peak(world, "outer", t0, world.clock.now())
        # triangular profile at the factory 275.02 deg/s^2: apex at sqrt(d / a), rate sqrt(a d)
        _, v_apex, _ = world.gimbals["outer"].state(np.array([t0 + math.sqrt(179.0 / 275.02)]))
        assert v_apex[0] == pytest.approx(math.sqrt(275.02 * 179.0), rel=1e-9)
        assert v_max > 200.0
    finally:
        drv.close()
        sim.stop()


def test_after_the_limit_lines_motion_stays_inside_the_station_envelope():
    world, sim, drv, moves = rig()
    try:
        moves.limits(STATION)
        moves.servo(["outer", "middle"])
        t0 = world.clock.now()
        moves.move_to({"outer": 179.0})
        drv.wait_in_position(["outer"], timeout_s=30.0)
        t1 = world.clock.now()
        v_max, a_max = peak(world, "outer", t0, t1)
        # trapezoid: cruises exactly at the P limit, accelerates exactly at it
        assert v_max <= 100.0 + 1e-9 and v_max == pytest.approx(100.0, abs=1e-9)
        assert a_max <= 200.0 + 1e-9
        assert drv.read().position_deg["outer"] == pytest.approx(179.0, abs=1e-6)

        # A rate demand above the R limit, sent by any client: clamped, never refused.
        assert raw(sim, ":Dem:Rate 1,150;:Mode:Rate 1") == (0, "OK")
        t2 = world.clock.now()
        world.clock.sleep(5.0)
        assert raw(sim, ":Read:Rate? 1;:Dem:Rate? 1") == (0, "100.000000;150.000000")
        v_max, a_max = peak(world, "outer", t2, world.clock.now())
        assert v_max == pytest.approx(100.0, abs=1e-9) and a_max <= 200.0 + 1e-9
        # Above the factory limit it is refused, and the axis keeps what it was doing.
        code, text = raw(sim, ":Dem:Rate 1,600")
        assert code == -222 and "exceeds 500" in text
        # OFF brakes at the programmed O acceleration (200), not the factory 275.02.
        assert raw(sim, ":Mode:Off 1") == (0, "OK")
        t3 = world.clock.now()
        _, v, a = world.gimbals["outer"].state(np.array([t3 + 0.1, t3 + 0.4, t3 + 0.6]))
        assert a[0] == pytest.approx(-200.0) and v[1] == pytest.approx(20.0) and v[2] == 0.0

        # A position demand beyond the programmed High position is clamped to it, no trip.
        assert raw(sim, ":Dem:Pos 2,100;:Mode:Pos 2") == (0, "OK")
        world.clock.sleep(10.0)
        assert raw(sim, ":Read:Pos? 2;:Int? 2") == (0, "90.000000;Close")
    finally:
        drv.close()
        sim.stop()


def test_reaching_a_programmed_position_limit_trips_and_latches():
    world, sim, drv, moves = rig()
    try:
        moves.limits(STATION)
        moves.servo("middle")
        t0 = world.clock.now()
        moves.rate("middle", 30.0)                   # inside the envelope, but runs into +90
        world.clock.sleep(10.0)
        assert drv.axis_states()["middle"] == AxisState("abort", "fault")
        assert sim.gimbal("middle").fault == "position limit"
        # 30 deg/s reached after 0.3 s at 100 deg/s^2 (0.3 s * 15 deg/s = 4.5 deg); then 85.5 deg
        # at 30 deg/s: the limit is reached at t0 + 0.3 + 2.85
        t_trip = t0 + 0.3 + 85.5 / 30.0
        p, v, _ = world.gimbals["middle"].state(np.array([t_trip - 1e-6, t_trip + 1e-6]))
        assert p[0] == pytest.approx(90.0, abs=1e-4) and v[0] == pytest.approx(30.0)
        # after it the factory abort deceleration: 366.693 deg/s^2
        assert v[1] == pytest.approx(30.0 - 366.693 * 1e-6, abs=1e-6)
        with pytest.raises(TableError, match="fault latched"):
            moves.servo("middle")
        moves.start()                                # the start lines reset latched faults
        # beyond the limit after braking, the axis closes again and may only come back inside
        moves.servo("middle")
        assert drv.axis_states()["middle"].interlock == "close"
        assert sim.gimbal("middle").state_at(world.clock.now())[0] > 90.0
        moves.move_to({"middle": 45.0})
        drv.wait_in_position(["middle"], timeout_s=30.0)
        assert drv.axis_states()["middle"].interlock == "close"
        code, _ = raw(sim, ":Dem:Rate 2,5;:Mode:Rate 2")     # but not further out
        world.clock.sleep(20.0)
        assert code == 0 and drv.axis_states()["middle"].interlock == "fault"
    finally:
        drv.close()
        sim.stop()
