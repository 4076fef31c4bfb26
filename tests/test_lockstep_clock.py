"""Virtual time: the hub advances only when every participant waits and no byte is in flight."""
import threading
import time

import pytest

from labkit.core.clock import LockstepClock
from labkit.sim.lockstep import LockstepHub


@pytest.fixture
def hub():
    h = LockstepHub()
    yield h
    h.close()


def test_sleeps_advance_virtual_time_exactly(hub):
    clock = LockstepClock(hub.address)
    stamps = []
    for _ in range(5):
        clock.sleep(0.25)
        stamps.append(clock.now())
    assert stamps == [0.25, 0.5, 0.75, 1.0, 1.25]
    clock.close()


def test_two_participants_interleave_by_deadline(hub):
    clock = LockstepClock(hub.address)
    log = []
    p = clock.participant("poller")

    def poller():
        with p:
            for _ in range(4):
                clock.sleep(0.1)
                log.append(("poll", round(clock.now(), 9)))

    th = threading.Thread(target=poller)
    th.start()
    for _ in range(2):
        clock.sleep(0.15)
        log.append(("main", round(clock.now(), 9)))
    clock.sleep(1.0)          # a participant that blocks outside the clock would stop time
    th.join(5)
    clock.close()
    assert [e for e in log if e[0] == "poll"] == [("poll", 0.1), ("poll", 0.2), ("poll", 0.3), ("poll", 0.4)]
    assert [e for e in log if e[0] == "main"] == [("main", 0.15), ("main", 0.3)]


def test_time_waits_for_bytes_in_flight(hub):
    """The simulator wrote 10 bytes at t=0.5: time stays there until the host has read them."""
    clock = LockstepClock(hub.address)
    hub.on_advance(lambda t: hub.note_sim_io("imu", tx=10) if t == 0.5 else None)
    seen = []
    p = clock.participant("reader")
    got = threading.Event()

    def reader():
        with p:
            with clock.waiting(None):
                got.wait(5)
            seen.append(clock.now())
            clock.note_io("imu", rx=10)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    clock.sleep(0.5)
    assert clock.now() == 0.5
    # the main participant asks for 1.0; the hub must not get there before the reader read
    got.set()
    clock.sleep(0.5)
    assert seen == [0.5] and clock.now() == 1.0
    assert hub.stalls == 0
    clock.close()


def test_time_waits_for_a_reader_that_has_not_got_to_the_bytes_yet(hub):
    """The simulator wrote 10 bytes at t=0.5 and every participant waits, the reader too (it has
    not been scheduled yet): time stays at 0.5 until the host has read them."""
    clock = LockstepClock(hub.address)
    hub.on_advance(lambda t: hub.note_sim_io("imu", tx=10) if t == 0.5 else None)
    seen = []
    p = clock.participant("reader")
    go = threading.Event()

    def reader():
        with p:
            with clock.waiting(None):
                go.wait(5)              # idle, the bytes unread
            seen.append(clock.now())
            clock.note_io("imu", rx=10)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    clock.sleep(0.5)
    threading.Timer(0.3, go.set).start()   # it gets to them 0.3 s of wall time later
    clock.sleep(0.5)
    th.join(5)
    assert seen == [0.5] and clock.now() == 1.0
    assert hub.stalls == 0
    clock.close()


def test_time_waits_for_the_simulator_to_read_a_command(hub):
    """The host wrote 5 bytes at t=0: time stays there until the simulator has read them."""
    clock = LockstepClock(hub.address)
    clock.note_io("aux", tx=5)
    seen = []

    def simulator():
        time.sleep(0.3)                 # wall time: the hub has had every chance to move on
        seen.append(hub.t)
        hub.note_sim_io("aux", rx=5)

    th = threading.Thread(target=simulator, daemon=True)
    th.start()
    clock.sleep(1.0)
    th.join(5)
    assert seen == [0.0] and clock.now() == 1.0
    assert hub.stalls == 0
    clock.close()


def test_a_wake_ends_a_wait_early_and_stops_time(hub):
    clock = LockstepClock(hub.address)
    wake = clock.wake()
    p = clock.participant("ticker")

    def ticker():
        with p:
            while not wake.is_set():
                clock.sleep(0.1)
                if clock.now() >= 1.0:
                    wake.set()

    th = threading.Thread(target=ticker, daemon=True)
    th.start()
    woken = clock.wait(wake, 1000.0)
    t = clock.now()
    assert woken and 1.0 <= t <= 1.1 + 1e-9
    th.join(5)
    clock.close()


def test_time_stops_at_a_simulator_event(hub):
    """A simulator's declared event is a stop of time like a participant's deadline: output
    produced in on_advance leaves at that instant, whatever the processes wait for."""
    clock = LockstepClock(hub.address)
    produced = []

    def advance(t):
        produced.append(t)
        hub.set_event("gps", t + 0.3 if t < 1.0 else None)
    hub.on_advance(advance)
    hub.set_event("gps", 0.3)
    clock.sleep(2.0)
    assert clock.now() == 2.0
    # on_advance(2.0) runs in the hub's thread once the agent has acknowledged 2.0
    import time
    end = time.monotonic() + 5.0
    while len(produced) < 5 and time.monotonic() < end:
        time.sleep(0.001)
    assert produced == pytest.approx([0.3, 0.6, 0.9, 1.2, 2.0])
    clock.close()
