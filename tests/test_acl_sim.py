"""The simulated controller's semantics for the forms public drivers send, its test options
(ignored lines, watchdog emulation), executed line by line on a stepped clock."""
import pytest

from labkit.sim.acutrol import TableSimulator, WatchdogEmulation
from labkit.sim.world import World


from labkit.testing import StepClock  # noqa: E402

SteppedClock = StepClock

def controller(**options):
    world = World(clock=SteppedClock())
    return world, TableSimulator(world, **options).controller


def ask(ctl, line):
    _, code, text = ctl.execute(line)
    return code, text


def test_public_driver_lines_run():
    world, ctl = controller()
    for line in (":lim:acc rate,1,20", ":lim:rate pos,1,100", ":int:close 1", ":mode 1,rate"):
        assert ask(ctl, line) == (0, "OK"), line
    assert ask(ctl, ":limit:acc? rate,1;:lim:rate? pos,1") == (0, "20.000000;100.000000")
    assert ask(ctl, ":mode? 1;*stb?;:interlock? 1") == (0, "Rate;1;Close")
    assert ask(ctl, ":dem:rate 1,10") == (0, "OK")
    world.clock.sleep(1.0)                                    # 0.5 s ramp at 20 deg/s^2
    assert ask(ctl, ":read:rate? 1") == (0, "10.000000")
    assert ask(ctl, ":mode 1,pos;:dem:delta 1,30") == (0, "OK")
    world.clock.sleep(30.0)
    p_before = float(ask(ctl, ":dem:pos? 1")[1])
    assert ask(ctl, ":Mode? 1;:R:P? 1") == (0, f"Position;{p_before:.6f}")


def test_mode_argument_form_equals_the_leaf_form():
    world, ctl = controller()
    ask(ctl, ":Int:Close ALL")
    assert ask(ctl, ":Mode ALL,Position;:Mode? 1;Mode? 2") == (0, "Position;Position")
    assert ask(ctl, ":mode 2,off;:mode? 2") == (0, "Off")
    assert ask(ctl, ":mode 3,abo;:mode? 3") == (0, "Abort")
    assert ask(ctl, ":mode 3,arate") == (-221, "absolute-rate mode is not simulated")
    assert ask(ctl, ":mode 1,a")[0] == -141


def test_combined_limit_to_all_axes_and_the_word_forms_read_back_alike():
    world, ctl = controller()
    assert ask(ctl, ":Limit ALL,synthesis,50,60,70") == (0, "OK")
    assert ask(ctl, ":Limit? 1,S;Limit? 3,synth") == (0, "50.000000,60.000000,70.000000;"
                                                         "50.000000,60.000000,70.000000")
    assert ask(ctl, ":Limit:Rate? S,2;:Limit:Acc? syn,2") == (0, "50.000000;60.000000")
    assert ask(ctl, ":Limit 1,R,501,10")[0] == -222           # beyond the factory rate


def test_ignored_command_lines_are_acknowledged_and_not_executed():
    world, ctl = controller(ignored_commands=(r":Limit 2,R,.*",))
    assert ask(ctl, ":Limit 2,R,10,10") == (0, "OK")
    assert ask(ctl, ":Limit 1,R,10,10") == (0, "OK")
    assert ask(ctl, ":Limit? 2,R;Limit? 1,R") == (0, "750.000000,366.693000,10000.000000;"
                                                      "10.000000,10.000000,10000.000000")


WD = WatchdogEmulation(arm=(":Util:Watchdog:Period 2", ":Util:Watchdog ON"),
                       kick=":Util:Watchdog:Kick", period_s=2.0, disarm=(":Util:Watchdog OFF",))


def test_watchdog_lines():
    world, ctl = controller(watchdog=WD)
    assert ask(ctl, ":util:watchdog:kick") == (-221, "host-link watchdog is not armed")
    assert ask(ctl, ":Util:Watchdog:Period 2") == (0, "OK") and ctl.watchdog_deadline_s is None
    assert ask(ctl, ":Int:Close 1;:Dem:Rate 1,5;:Mode:Rate 1") == (0, "OK")
    assert ask(ctl, "  :UTIL:WATCHDOG   ON ") == (0, "OK") and ctl.watchdog_deadline_s == 2.0
    world.clock.sleep(1.5)
    assert ask(ctl, ":Util:Watchdog:Kick") == (0, "OK") and ctl.watchdog_deadline_s == 3.5
    world.clock.sleep(1.9)
    assert ask(ctl, ":Int? 1") == (0, "Close")
    world.clock.sleep(0.1)                                    # t = 3.5: expired
    assert ask(ctl, ":Int? 1;Int? 2") == (0, "Open;Open")
    code, text = ask(ctl, ":Util:Watchdog:Kick")
    assert code == -200 and "expired at t=3.500000 s" in text
    assert ask(ctl, ":Util:Watchdog ON;") != (0, "OK")       # a watchdog line is matched whole
    assert ask(ctl, ":Util:Watchdog ON") == (0, "OK")
    assert ask(ctl, ":Util:Watchdog OFF") == (0, "OK") and ctl.watchdog_deadline_s is None
    world.clock.sleep(10.0)
    assert ask(ctl, ":Util:Watchdog:Kick")[0] == -221


def test_watchdog_emulation_needs_arm_lines_and_a_period():
    with pytest.raises(ValueError):
        WatchdogEmulation(arm=(), kick="k", period_s=1.0)
    with pytest.raises(ValueError):
        WatchdogEmulation(arm=("a",), kick="k", period_s=0.0)
