"""The table telemetry says when it falls below half its rate (a slow controller link) and when
it is back, in virtual time: a fake controller whose read-back takes longer from a given
instant."""
import re
import time

import pytest

from labkit.core.clock import GRID_OFFSET_S, LockstepClock
from labkit.instruments.protocols import TableState
from labkit.procedure.telemetry import SLOW_WINDOW_S, TablePoller
from labkit.sim.lockstep import LockstepHub

AXES = ("outer", "middle", "inner")


class SlowController:
    """Answers a read-back at once, or after `latency_s` of clock time within [slow_from, slow_to)."""

    def __init__(self, clock, latency_s, slow_from_s, slow_to_s):
        self.clock, self.latency_s = clock, latency_s
        self.slow_from_s, self.slow_to_s = slow_from_s, slow_to_s

    def read_with_interlocks(self):
        if self.slow_from_s <= self.clock.now() < self.slow_to_s:
            self.clock.sleep(self.latency_s)
        zero = {a: 0.0 for a in AXES}
        return TableState(position_deg=dict(zero), rate_dps=dict(zero)), \
            {a: "open" for a in AXES}


class Writer:
    def __init__(self):
        self.rows = 0

    def append_telemetry(self, t, pos, rate):
        self.rows += len(t)

    def maybe_flush(self):
        pass


@pytest.fixture
def clock():
    hub = LockstepHub()
    c = LockstepClock(hub.address)
    yield c
    c.close()
    hub.close()


def run_poller(clock, table, until_s):
    said = []
    poller = TablePoller(table, Writer(), clock, 0.0, AXES, rate_hz=10.0)
    poller.on_warning = lambda message, level: said.append((round(clock.now(), 6), level, message))
    poller.start()
    clock.sleep(until_s)
    poller.stop()
    return poller, said


def test_telemetry_below_half_its_rate_is_said_once_and_its_return_too(clock):
    # 0.5 s per read-back from 20 s to 40 s: 2 Hz against the 10 Hz target
    poller, said = run_poller(clock, SlowController(clock, 0.5, 20.0, 40.0), 60.0)
    levels = [level for _, level, _ in said]
    assert levels == ["warning", "info"], said
    (t_slow, _, slow), (t_back, _, back) = said
    rate_hz = float(re.search(r"at ([0-9.]+) Hz", slow).group(1))
    assert rate_hz < 5.0 and "below half its 10 Hz" in slow
    # said when the last 5 s hold fewer than 25 reads: 10 (25 - t) + 2 (t - 20) < 25 from
    # t = 23.1 s on (to within one slow read, 0.5 s)
    assert SLOW_WINDOW_S == 5.0 and 23.1 <= t_slow <= 23.7, said
    # back when they hold 25 again: 2 (45 - t) + 10 (t - 40) >= 25 from t = 40.6 s
    assert 40.6 <= t_back <= 41.2 and "back at" in back, said


def test_a_steady_link_says_nothing(clock):
    poller, said = run_poller(clock, SlowController(clock, 0.0, 0.0, 0.0), 30.0)
    assert said == [] and not poller.slow and poller.n >= 299


class Stamps(SlowController):
    """A controller that answers at once and notes the clock time of every read-back."""

    def __init__(self, clock):
        super().__init__(clock, 0.0, 0.0, 0.0)
        self.t = []

    def read_with_interlocks(self):
        self.t.append(self.clock.now())
        return super().read_with_interlocks()


def test_a_hold_reads_at_its_rate_on_the_shared_grid_and_its_end_reads_no_sooner(clock):
    """While the engine holds the table still the poller reads at the hold rate, at whole
    periods + GRID_OFFSET_S of the clock (never on a whole second or tenth, where plans' steps
    fall); when the hold ends it goes back to the moving rate's grid, not to a read at that
    very instant (where the engine is acting, and a read would race it)."""
    table = Stamps(clock)
    poller = TablePoller(table, Writer(), clock, 0.0, AXES, rate_hz=10.0, hold_rate_hz=1.0)
    poller.on_warning = lambda message, level: None
    poller.start()
    clock.sleep(1.0)
    poller.hold(True)
    clock.sleep(10.0)                        # t = 11.0: a step boundary
    poller.hold(False)
    clock.sleep(1.0)
    poller.stop()
    t = [round(x, 9) for x in table.t]
    assert t[:10] == [round(k / 10 + GRID_OFFSET_S, 9) for k in range(10)], t[:11]
    # the read due at 1.05 was planned before the hold began; then whole seconds + 0.05
    held = [x for x in t if 1.0 < x <= 11.0]
    assert held == [round(k + GRID_OFFSET_S, 9) for k in range(1, 11)], held
    moving_after = [x for x in t if x > 11.0]
    assert 11.0 not in t and moving_after == [round(11.0 + k / 10 + GRID_OFFSET_S, 9)
                                               for k in range(10)], moving_after
    assert not any(abs(x * 10 - round(x * 10)) < 1e-6 for x in t), t   # no tenth, no second
    assert poller.rate_hz == 10.0 and not poller.holding


class LoggingController(SlowController):
    def __init__(self, clock):
        super().__init__(clock, 0.0, 0.0, 0.0)
        self.reads_s: list[float] = []

    def read_with_interlocks(self):
        self.reads_s.append(round(self.clock.now(), 9))
        return super().read_with_interlocks()


@pytest.mark.parametrize("poller_looks_first", [True, False])
def test_moving_then_holding_at_one_instant_reads_at_the_same_instant_either_order(
        clock, poller_looks_first):
    # A static step ending and the next static one starting at one instant: hold(False) then
    # hold(True). Whether the telemetry thread re-plans between the two or after both is the
    # machine's choice; the next read must not depend on it (it did: 0.05 s or 0.35 s later).
    table = LoggingController(clock)
    poller = TablePoller(table, Writer(), clock, 0.0, AXES, rate_hz=10.0, hold_rate_hz=2.0)
    poller.hold(True)
    poller.start()
    clock.sleep(5.2)
    if poller_looks_first:
        poller.hold(False)
        part = poller._part
        while poller._reschedule or part.state != 1:     # re-planned and waiting again
            time.sleep(0.001)
        poller.hold(True)
    else:
        with clock._lock:              # the telemetry thread cannot leave its wait meanwhile
            poller.hold(False)
            poller.hold(True)
    clock.sleep(1.0)
    poller.stop()
    after = [t for t in table.reads_s if t > 5.2]
    # the moving grid's next instant (10 Hz, GRID_OFFSET_S), then the holding grid's (2 Hz)
    assert after[:2] == [pytest.approx(5.2 + GRID_OFFSET_S), pytest.approx(5.5 + GRID_OFFSET_S)]
