"""Driver -> pyvisa-py (SOCKET resource) -> TableSimulator on 127.0.0.1, in both framings,
on a simulated clock running 20x. The table moves the one way a run moves it: the plan's lines
(acl_commands) through `send`, here by labkit.testing.TableMoves."""
import math
import socket
import struct

import numpy as np
import pytest

from labkit.core.errors import AclError, TableFault
from labkit.core.axes import full_envelope
from labkit.instruments.acutrol import Acl3000
from labkit.instruments.protocols import AxisState
from labkit.testing import TableMoves

DEFAULT_AXES = full_envelope()
from labkit.sim.acutrol import TableFaults, TableSimulator
from labkit.core.clock import SimClock
from labkit.sim.world import World

AXES = list(DEFAULT_AXES)


@pytest.fixture(params=["tcp", "gpib"])
def rig(request, tmp_path):
    world = World(clock=SimClock(speed=20))
    log = tmp_path / "acl.log"
    sim = TableSimulator(world, framing=request.param, log_path=str(log))
    drv = Acl3000(sim.start(), framing=request.param, clock=world.clock, poll_s=0.05)
    drv.open()
    yield world, sim, drv, log
    drv.close()
    sim.stop()


def started(drv) -> TableMoves:
    moves = TableMoves(drv)
    moves.start()
    moves.servo(AXES)
    return moves


def test_identify_servo_and_a_position_move_lands(rig):
    world, sim, drv, _ = rig
    assert "ACL3000" in drv.identify()
    moves = started(drv)
    assert drv.axis_states() == {a: AxisState("off", "close") for a in AXES}
    target = {"outer": 90.0, "middle": -45.0, "inner": 179.0}
    t0 = world.clock.now()
    moves.move_to(target)
    drv.wait_in_position(AXES, timeout_s=30.0)
    t1 = world.clock.now()
    end = drv.read()
    for a in AXES:
        assert abs(end.position_deg[a] - target[a]) <= drv.position_tol_deg
        assert drv.query(f":Stat:CSR? A{DEFAULT_AXES[a].number}DYN,8") == "1"   # profile complete
    assert all(abs(r) <= drv.rate_tol_dps for r in end.rate_dps.values())
    # the outer move needs at least its time-optimal duration: 2 sqrt(d / a) (triangular)
    assert t1 - t0 >= 2 * math.sqrt(90.0 / DEFAULT_AXES["outer"].max_accel_dps2)
    # what the IMU simulator sees: the same motion, within the limits, ending at rest
    t = np.linspace(t0, t1, 5001)
    p, v, acc = world.gimbals["outer"].state(t)
    assert np.abs(v).max() <= DEFAULT_AXES["outer"].max_rate_dps + 1e-9
    assert np.abs(acc).max() <= DEFAULT_AXES["outer"].max_accel_dps2 + 1e-9
    assert p[-1] == pytest.approx(90.0, abs=1e-9) and v[-1] == 0.0


def test_rate_mode_reaches_6_dps_without_overshoot(rig):
    world, sim, drv, _ = rig
    moves = started(drv)
    t0 = world.clock.now()
    moves.rate("outer", 6.0, accel_dps2=1.5)     # a 4 s ramp, so the read-back samples it
    held = drv.read_limits({("outer", "R"): (DEFAULT_AXES["outer"].max_rate_dps, 1.5)})
    assert held.matches and held.axes["outer"].modes["R"].accel_dps2 == pytest.approx(1.5)
    rates = []
    while world.clock.now() < t0 + 6.0:
        rates.append(drv.read().rate_dps["outer"])
        world.clock.sleep(0.05)
    drv.wait_rate_steady("outer", 6.0, timeout_s=10.0, settle_s=1.0)
    tol = drv.rate_tol_dps
    assert max(rates) <= 6.0 + tol and rates[-1] == pytest.approx(6.0, abs=tol)
    assert np.all(np.diff(rates) >= -1e-6)          # rising, never above the demand
    assert sum(0.5 < r < 5.5 for r in rates) >= 5    # the ramp itself was observed
    _, v, _ = world.gimbals["outer"].state(np.linspace(t0, world.clock.now(), 20001))
    assert v.max() <= 6.0 + 1e-12


def test_safe_stop_leaves_every_axis_off_open_and_unlocked(rig):
    world, sim, drv, log = rig
    started(drv).rate("inner", 20.0)
    report = drv.safe_stop()
    assert all(outcome == "ok" for _, outcome in report.lines) and report.confirmed
    logged = [line for _, line in sim.command_log]
    for n in (1, 2, 3):
        assert f":Mode:Off {n}" in logged and f":Int:Open {n}" in logged
    assert logged.index(":Mode:Off 3") < logged.index(":Int:Open 1") < logged.index(":Util:Lock OFF")
    assert [sim.gimbal(a).interlock for a in AXES] == ["open"] * 3
    assert sim.controller.lockout is False
    # the log file carries the same lines, one "<t_s>\t<command>" per line, flushed as received
    on_disk = [ln.split("\t", 1) for ln in log.read_text().splitlines()]
    assert [c for _, c in on_disk] == logged
    assert [float(t) for t, _ in on_disk] == pytest.approx([t for t, _ in sim.command_log], abs=1e-6)
    again = drv.safe_stop()            # idempotent
    assert again.confirmed and again.lines == report.lines


def test_controller_refusals_raise_acl_error_with_its_text(rig):
    world, sim, drv, _ = rig
    moves = TableMoves(drv)
    moves.start()                      # interlocks still open
    with pytest.raises(AclError, match="interlock is open") as e:
        moves.rate("outer", 6.0)
    assert e.value.code == -221
    moves.servo("middle")
    with pytest.raises(AclError, match="synthesis is entered from position mode"):
        drv.send([":Dem:Osc 2,1,0.2,0;:Mode:Synth 2"])
    assert drv.axis_states()["middle"] == AxisState("off", "close")


def test_injected_interlock_fault_latches_until_reset():
    world = World(clock=SimClock(speed=20))
    t_fault = world.clock.now() + 10.0
    sim = TableSimulator(world, faults=TableFaults(interlock_fault_at_s=t_fault, axis="middle"))
    with sim:
        drv = Acl3000(sim.resource, clock=world.clock)
        with drv:
            moves = started(drv)
            moves.rate("middle", 30.0)
            with pytest.raises(TableFault, match="middle"):
                drv.wait_rate_steady("middle", 100.0, timeout_s=40.0)
            assert world.clock.now() >= t_fault
            assert drv.axis_states()["middle"] == AxisState("abort", "fault")
            # the IMU sees the abort: full factory deceleration from 30 deg/s at t_fault, then rest
            t = np.linspace(t_fault - 1.0, t_fault + 1.0, 2001)
            _, v, _ = world.gimbals["middle"].state(t)
            brake_s = 30.0 / DEFAULT_AXES["middle"].max_accel_dps2
            assert np.allclose(v[t < t_fault], 30.0) and np.all(v[t > t_fault + brake_s] == 0.0)
            with pytest.raises(AclError, match="fault latched"):
                moves.servo("middle")
            moves.start()              # the start lines reset latched faults
            assert drv.axis_states()["middle"].interlock == "open"
            moves.servo("middle")
            assert drv.axis_states()["middle"].interlock == "close"
            drv.safe_stop()


def test_raw_tcp_framing_of_a_parse_error():
    with (TableSimulator(World(clock=SimClock(speed=20))) as sim,
          socket.create_connection(("127.0.0.1", sim.port), timeout=2.0) as s):
        s.sendall(b":D:P,3,10.5\n:Dem:Pos 3,10.5\n")
        code, n = struct.unpack("<iI", s.recv(8, socket.MSG_WAITALL))
        text = s.recv(n, socket.MSG_WAITALL).decode()
        assert code == -102 and "space" in text
        assert struct.unpack("<iI", s.recv(8, socket.MSG_WAITALL)) == (0, 2)
        assert s.recv(2, socket.MSG_WAITALL) == b"OK"


def test_gpib_framing_answers_queries_only_and_queues_errors():
    with (TableSimulator(World(clock=SimClock(speed=20)), framing="gpib") as sim,
          socket.create_connection(("127.0.0.1", sim.port), timeout=2.0) as s):
        s.sendall(b":Util:Lock ON\n:Dem:Postion 1,3\n*IDN?\n:Q:Err?\n:Q:Err?\n")
        data = b""
        while data.count(b"\n") < 3:
            data += s.recv(4096)
        idn, err, none = data.decode().splitlines()
        assert "ACL3000" in idn and err.startswith("-113,") and none == '0,"No error"'


def test_safe_stop_after_the_simulator_died_never_raises(rig):
    world, sim, drv, _ = rig
    started(drv)
    sim.stop()
    report = drv.safe_stop()
    assert not report.confirmed and len(report.lines) >= 7
    assert all(outcome != "ok" for _, outcome in report.lines)


def ask(sim, line):
    t, code, text = sim.controller.execute(line)
    return code, text


def test_controller_vocabulary_beyond_the_driver():
    """Status register, legacy limits, raw variables, commons and the error queue."""
    world = World(clock=SimClock(speed=20))
    sim = TableSimulator(world)
    assert ask(sim, ":U:L ON;:Int:Close ALL") == (0, "OK")
    assert ask(sim, "*STB?") == (0, "1")
    assert ask(sim, ":Util:Lock?;:Util:Form?") == (0, "ON;Float")
    assert ask(sim, ":Stat:CSR? A2DYN") == (0, str(1 | 1 << 8))        # closed, at rest in OFF
    assert (ask(sim, ":Limit:Rate R,2,40;:Limit:Acc R,2,8;:Limit:Rate? R,2;Acc? R,2")
            == (0, "40.000000;8.000000"))
    assert ask(sim, ":Limit? 2,R") == (0, "40.000000,8.000000,10000.000000")
    assert ask(sim, ":Dem:Rate 2,50;:Mode:Rate 2")[0] == 0           # clamped to the R limit
    world.clock.sleep(10.0)
    assert float(ask(sim, ":Read:Var? 2083")[1]) == pytest.approx(40.0)
    assert ask(sim, ":Stat:CSR? A2DYN,9;CSR? A2DYN,8") == (0, "1;0")   # rate profile complete
    assert ask(sim, ":Mode? 2;:Dem:Rate? 2") == (0, "Rate;50.000000")
    assert ask(sim, ":Limit:Vtrip 2,30")[0] == 0                      # below the present rate
    world.clock.sleep(0.5)
    assert ask(sim, ":Int? 2;*STB?") == (0, "Fault;3")
    assert ask(sim, ":Limit:High 2,10;:Limit:High? 2") == (0, "10.000000")   # a fence on a continuous axis
    code, _ = ask(sim, ":Dem:Rate 9,1")
    assert code == -224
    assert ask(sim, "*ESR?") == (0, str(1 << 4)) and ask(sim, "*ESR?") == (0, "0")
    assert ask(sim, ":Q:Err?")[1].startswith("-224,") and ask(sim, ":Q:Err?") == (0, '0,"No error"')
    assert ask(sim, ":Query:Error? -222") == (0, '"Data out of range"')
    assert ask(sim, ":Limit:Abs? 1")[1] == "500.000000,275.020000,10000.000000,-1.0E+38,1.0E+38,550.000000"
    assert ask(sim, ":U:F Binary")[0] == -221
    assert ask(sim, ":Dem:Osc 3,1,0.5,0;:Dem:Osc? 3") == (0, "1.000000,0.500000,0.000000")
    assert ask(sim, "*CLS;*OPC?") == (0, "1")
    # a line that fails part-way keeps what ran before the failure, nothing after it
    assert ask(sim, ":Dem:Pos 1,10;Pos 7,1;Pos 3,20")[0] == -224
    assert ask(sim, ":Dem:Pos? 1;Pos? 3") == (0, "10.000000;0.000000")


def test_injected_velocity_trip_reads_back_as_a_fault():
    world = World(clock=SimClock(speed=20))
    sim = TableSimulator(world, faults=TableFaults(velocity_trip_at_s=world.clock.now() + 2.0, axis="inner"))
    assert ask(sim, ":Int:Close 3;:Dem:Rate 3,10;:Mode:Rate 3") == (0, "OK")
    assert ask(sim, ":Int? 3") == (0, "Close")
    world.clock.sleep(2.5)
    assert ask(sim, ":Int? 3;:Mode? 3;:Stat:CSR? A3DYN,1") == (0, "Fault;Abort;1")
    assert sim.gimbal("inner").fault == "velocity trip"
    assert ask(sim, ":Int:Close 3")[0] == -300
    assert ask(sim, ":Int:Reset;:Int:Close 3;:Int? 3") == (0, "Close")
