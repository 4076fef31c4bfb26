"""Host-link watchdog as station configuration: the driver's arm/kick/disarm lines (literal
bytes) and the simulator's opt-in emulation end to end. No public source documents a watchdog
on the ACL3000; the lines here are examples a lab would replace with its controller's own."""
import numpy as np
import pytest

from labkit.core.errors import AclError
from labkit.core.station import WatchdogConfig
from labkit.instruments.acutrol import Acl3000
from labkit.sim.acutrol import TableSimulator, WatchdogEmulation
from labkit.sim.world import World
from labkit.testing import StepClock, ProtocolScript, tcp_reply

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


def test_without_a_watchdog_nothing_is_sent():
    drv, script = make([], watchdog=None)
    assert (drv.arm_watchdog(), drv.kick_watchdog(), drv.disarm_watchdog()) == (False, False, False)
    assert script.written == b""


def test_arm_kick_disarm_lines_and_kicks_riding_on_traffic():
    drv, script = make([
        (b":Util:Watchdog:Period 2\n", OK), (b":Util:Watchdog ON\n", OK),
        (b"*IDN?\n", tcp_reply("A,B")),                                     # 0.9 s: not due yet
        (b":Util:Watchdog:Kick\n", OK), (b"*IDN?\n", tcp_reply("A,B")),    # 1.0 s: half a period
        (b":Util:Watchdog:Kick\n", OK),                                     # explicit
        (b":Util:Watchdog OFF\n", OK), (b"*IDN?\n", tcp_reply("A,B")),     # disarmed: no kick
    ])
    assert drv.arm_watchdog() and drv.watchdog_armed
    drv.clock.sleep(0.9)
    drv.identify()
    drv.clock.sleep(0.1)
    drv.identify()
    assert drv.kick_watchdog()
    assert drv.disarm_watchdog() and not drv.watchdog_armed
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
    drv.arm_watchdog()
    drv.clock.sleep(3.0)
    drv._command([":Mode:Off 1"])
    assert "expired" in drv.watchdog_error and not drv.watchdog_armed
    drv.clock.sleep(3.0)
    drv._command([":Mode:Off 2"])
    script.assert_done()


def test_an_explicit_kick_that_is_refused_raises():
    drv, script = make([(b":Util:Watchdog:Period 2\n", OK), (b":Util:Watchdog ON\n", OK),
                        (b":Util:Watchdog:Kick\n", tcp_reply("host-link watchdog is not armed", -221))])
    drv.arm_watchdog()
    with pytest.raises(AclError, match="not armed"):
        drv.kick_watchdog()
    assert not drv.watchdog_armed


@pytest.fixture(params=["tcp", "gpib"])
def rig(request):
    world = World(clock=SteppedClock())
    sim = TableSimulator(world, framing=request.param, watchdog=WatchdogEmulation.of(WD))
    drv = Acl3000(sim.start(), framing=request.param, clock=world.clock, watchdog=WD, poll_s=0.05)
    drv.open()
    yield world, sim, drv
    drv.close()
    sim.stop()


def last_kick_s(sim):
    return max(t for t, line in sim.command_log if line == WD.kick)


def test_kicked_watchdog_keeps_the_axes_running_and_a_silent_host_stops_them(rig):
    world, sim, drv = rig
    drv.servo(["outer", "inner"], True)
    assert drv.arm_watchdog()
    drv.set_rate("outer", 10.0)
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
    assert drv.interlock_state("outer") == "open"
    assert "expired" in drv.watchdog_error and not drv.watchdog_armed
    assert drv.arm_watchdog()                              # armed again after a restart
    assert drv.kick_watchdog()


def test_disarmed_watchdog_never_stops_anything(rig):
    world, sim, drv = rig
    drv.servo(["outer"], True)
    drv.arm_watchdog()
    drv.set_rate("outer", 10.0)
    drv.disarm_watchdog()
    world.clock.sleep(10.0)
    assert drv.interlock_state("outer") == "close"
    assert drv.read_rates()["outer"] == pytest.approx(10.0)
