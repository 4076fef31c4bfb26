"""Host-link watchdog as station configuration: its arm lines go with a plan's start lines and
its disarm lines end the safe stop; the driver kicks it on the traffic in between (literal
bytes), and the simulator's opt-in emulation end to end, a whole run included. No public source
documents a watchdog on the ACL3000; the lines here are examples a lab would replace with its
controller's own."""
import numpy as np
import pytest

from labkit.core.station import WatchdogConfig, load_station_text
from labkit.core.status import EndStatus
from labkit.instruments.acutrol import Acl3000
from labkit.procedure.plan import compile_plan_text
from labkit.sim.acutrol import TableSimulator, WatchdogEmulation
from labkit.sim.world import World
from labkit.testing import SimulatedBench, StepClock, ProtocolScript, TableMoves, tcp_reply

WD = WatchdogConfig(arm=[":Util:Watchdog:Period 2", ":Util:Watchdog ON"], kick=":Util:Watchdog:Kick",
                    period_s=2.0, disarm=[":Util:Watchdog OFF"])
OK = tcp_reply("OK")


SteppedClock = StepClock

def make(pairs, watchdog=WD):
    script = ProtocolScript(pairs)
    drv = Acl3000("TCPIP0::127.0.0.1::9878::SOCKET", clock=SteppedClock(), watchdog=watchdog,
                  resource_manager=script.resource_manager())
    drv.open()
    return drv, script


def armed(drv):
    """What a run does: the arm lines among the start lines, then the driver told so."""
    drv.send(WD.arm)
    drv.note_watchdog_armed()


IDN = (b"*IDN?\n", tcp_reply("A,B"))


def test_without_a_watchdog_no_kick_is_ever_sent():
    drv, script = make([IDN], watchdog=None)
    drv.note_watchdog_armed()
    drv.clock.sleep(10.0)
    drv.identify()
    script.assert_done()


def test_kicks_ride_on_traffic_from_the_arm_lines_to_the_disarm_lines():
    drv, script = make([
        (b":Util:Watchdog:Period 2\n", OK), (b":Util:Watchdog ON\n", OK),
        IDN,                                                                # 0.9 s: not due yet
        (b":Util:Watchdog:Kick\n", OK), IDN,                                # 1.0 s: half a period
        (b":Util:Watchdog OFF\n", OK),                                      # 1.5 s: not due
        IDN,                                                                # disarmed: no kick
    ])
    armed(drv)
    assert drv.watchdog_armed
    drv.clock.sleep(0.9)
    drv.identify()
    drv.clock.sleep(0.1)
    drv.identify()
    drv.clock.sleep(0.5)
    drv.send(WD.disarm)
    assert not drv.watchdog_armed
    drv.clock.sleep(5.0)
    drv.identify()
    script.assert_done()


def test_a_refused_kick_never_blocks_the_line_it_rode_on():
    drv, script = make([
        (b":Util:Watchdog:Period 2\n", OK), (b":Util:Watchdog ON\n", OK),
        (b":Util:Watchdog:Kick\n", tcp_reply("host-link watchdog expired", -200)),
        (b":Mode:Off 1\n", OK),                                             # the stop still goes out
        (b":Mode:Off 2\n", OK),                                             # and no more kicks
    ])
    armed(drv)
    drv.clock.sleep(3.0)
    drv.send([":Mode:Off 1"])
    assert "expired" in drv.watchdog_error and not drv.watchdog_armed
    drv.clock.sleep(3.0)
    drv.send([":Mode:Off 2"])
    script.assert_done()


@pytest.fixture(params=["tcp", "gpib"])
def rig(request):
    world = World(clock=SteppedClock())
    sim = TableSimulator(world, framing=request.param, watchdog=WatchdogEmulation.of(WD))
    drv = Acl3000(sim.start(), framing=request.param, clock=world.clock, watchdog=WD, poll_s=0.05)
    drv.open()
    yield world, sim, drv, TableMoves(drv)
    drv.close()
    sim.stop()


def last_kick_s(sim):
    return max(t for t, line in sim.command_log if line == WD.kick)


def test_kicked_watchdog_keeps_the_axes_running_and_a_silent_host_stops_them(rig):
    world, sim, drv, moves = rig
    moves.servo(["outer", "inner"])
    armed(drv)
    moves.rate("outer", 10.0)
    drv.wait_rate_steady("outer", 10.0, settle_s=6.0)      # 6 s of polling: three periods
    kicks = [t for t, line in sim.command_log if line in (WD.kick, WD.arm[-1])]
    # a kick rides on the first line at least half a period after the last: gaps <= 1 s + poll
    assert len(kicks) >= 6 and max(np.diff(kicks)) <= WD.period_s / 2 + drv.poll_s + 1e-9
    assert [sim.gimbal(a).interlock for a in ("outer", "inner")] == ["close", "close"]
    deadline = last_kick_s(sim) + WD.period_s
    world.clock.sleep(3.0)                                 # the host says nothing
    g = sim.gimbal("outer")
    for a in ("outer", "inner"):
        sim.gimbal(a).update()                             # faults and stops apply lazily
    assert g.interlock == "open" and sim.gimbal("inner").interlock == "open"
    # braked from the deadline at the abort (factory) deceleration, 275.02 deg/s^2
    brake_s = 10.0 / 275.02
    _, v, _ = g.state(np.array([deadline - 1e-6, deadline + brake_s / 2, deadline + brake_s + 1e-6]))
    assert v[0] == pytest.approx(10.0) and v[1] == pytest.approx(5.0, abs=1e-3) and v[2] == 0.0
    # the next line's kick is refused (expired), the line itself still answers
    assert drv.axis_states()["outer"].interlock == "open"
    assert "expired" in drv.watchdog_error and not drv.watchdog_armed
    armed(drv)                                             # armed again after a restart
    world.clock.sleep(1.0)
    drv.identify()                                         # and kicked: accepted
    assert drv.watchdog_armed and drv.watchdog_error is None and last_kick_s(sim) == world.clock.now()


def test_disarmed_watchdog_never_stops_anything(rig):
    world, sim, drv, moves = rig
    moves.servo("outer")
    armed(drv)
    moves.rate("outer", 10.0)
    drv.send(WD.disarm)
    world.clock.sleep(10.0)
    assert drv.axis_states()["outer"].interlock == "close"
    assert drv.read().rate_dps["outer"] == pytest.approx(10.0)
    assert drv.watchdog_error is None                      # no kick after the disarm lines


def test_a_run_arms_it_with_its_start_lines_keeps_it_fed_and_disarms_it_at_its_stop(tmp_path):
    station = load_station_text(
        "table:\n  watchdog:\n    arm: [':Util:Watchdog:Period 2', ':Util:Watchdog ON']\n"
        "    kick: ':Util:Watchdog:Kick'\n    period_s: 2.0\n    disarm: [':Util:Watchdog OFF']\n")
    plan = compile_plan_text("name: t\nsteps:\n  - servo: on\n  - rate: {axis: outer, rate_dps: 10}\n"
                             "  - wait: {duration_s: 20}\n  - stop: all\n  - servo: off\n", station)
    assert list(plan.start_acl[-2:]) == WD.arm and list(plan.safe_stop_acl[-1:]) == WD.disarm
    with SimulatedBench(tmp_path, station=station,
                        table_options={"watchdog": WatchdogEmulation.of(WD)}) as bench:
        end = bench.run(plan)
        assert end.status == EndStatus.COMPLETED and end.table_safe, end.reason
        log = bench.table_sim.command_log
        sent = [line for _, line in log]
        armed_at = max(i for i, line in enumerate(sent) if line == WD.arm[-1])
        disarmed_at = max(i for i, line in enumerate(sent) if line == WD.disarm[0])
        fed = [t for t, line in log[armed_at:disarmed_at] if line in (WD.kick, WD.arm[-1])]
        assert len(fed) >= 20 and max(np.diff(fed)) < WD.period_s, np.diff(fed).max()   # never expires
        assert WD.kick not in sent[disarmed_at:] and bench.table.watchdog_error is None
        # the rate held through the 20 s wait: the watchdog never expired under the run
        assert all(bench.table_sim.gimbal(a).fault is None for a in ("outer", "middle", "inner"))
