"""The GPS simulator as an outside client sees it: pyserial on the real pty, pynmea2 parsing every
line with its checksum required."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import datetime, timezone

import pynmea2
import pytest
import serial

from labkit.core.clock import SimClock
from labkit.instruments.nmea_codec import ACK, NAK, sentence
from labkit.sim.gps import GpsFaults, GpsSimulator
from labkit.sim.gps_truth import StaticAntenna, no_fix
from labkit.sim.world import World

START = datetime(2006, 11, 20, 14, 31, 0, tzinfo=timezone.utc)
SPEED = 20.0                       # simulated seconds per wall second: 2 Hz output is 40 lines/s


@dataclass(frozen=True)
class OutageAntenna:
    """A static antenna that loses its position between t0_s and t1_s (world time)."""

    t0_s: float
    t1_s: float
    base: StaticAntenna = StaticAntenna()

    def fix_at(self, t_s):
        f = self.base.fix_at(t_s)
        return no_fix(t_s, f) if self.t0_s <= t_s < self.t1_s else f


@pytest.fixture
def sim_factory():
    sims = []

    def make(**kw):
        kw.setdefault("start_utc", START)
        world = World(clock=SimClock(speed=kw.pop("speed", SPEED)))
        sim = GpsSimulator(world, kw.pop("source", None), **kw)
        sim.start()
        sims.append(sim)
        port = serial.Serial(sim.path, 9600, timeout=2.0)
        return sim, port
    yield make
    for s in sims:
        s.stop()


def ask(port, line: bytes) -> bytes:
    port.reset_input_buffer()
    port.write(line)
    while True:
        reply = port.readline()
        if not reply or reply.startswith((b"$PASHR,ACK", b"$PASHR,NAK")):
            return reply


def read_lines(port, n: int) -> list[bytes]:
    out = []
    while len(out) < n:
        line = port.readline()
        assert line, "the simulator went silent"
        out.append(line)
    return out


def test_binds_only_a_pty(sim_factory):
    sim, port = sim_factory(messages=())
    assert sim.path.startswith("/dev/pts/")


@pytest.mark.parametrize("line, reply", [
    (b"$PASHS,NME,PER,0.5\r\n", ACK),
    (b"$PASHS,NME,PER,0.5*5F\r\n", ACK),              # with a correct checksum
    (b"$PASHS,NME,PER,0.5*5E\r\n", NAK),              # with a wrong one
    (b"$PASHS,NME,PER,0.3\r\n", NAK),                 # not a half-second step
    (b"$PASHS,NME,PER,1000\r\n", NAK),
    (b"$PASHS,NME,ALL,A,OFF\r\n", ACK),
    (b"$PASHS,NME,POS,B,ON\r\n", ACK),
    (b"$PASHS,NME,POS,E,ON\r\n", NAK),                # no port E
    (b"$PASHS,NME,GSV,A,ON\r\n", NAK),                # a message this receiver does not send
    (b"$PASHS,FOO\r\n", NAK),
    (b"hello\r\n", NAK),
])
def test_acknowledges_exactly_as_the_reference_says(sim_factory, line, reply):
    sim, port = sim_factory(messages=())
    assert ask(port, line) == reply


def test_pos_stream_at_2_hz_every_line_checks(sim_factory):
    sim, port = sim_factory(messages=())
    for cmd in (b"$PASHS,NME,ALL,A,OFF\r\n", b"$PASHS,NME,PER,0.5\r\n", b"$PASHS,NME,POS,A,ON\r\n"):
        assert ask(port, cmd) == ACK
    lines = read_lines(port, 12)
    times = []
    for raw in lines:
        assert raw.endswith(b"\r\n") and raw.startswith(b"$PASHR,POS,")
        msg = pynmea2.parse(raw.decode("ascii").strip(), check=True)
        assert isinstance(msg, pynmea2.types.proprietary.ash.ASHRPOS)
        assert msg.data[-1] == "ZX02"
        assert msg.latitude == pytest.approx(sim.world.site.latitude_deg, abs=1e-8)
        assert msg.longitude == pytest.approx(sim.world.site.longitude_deg, abs=1e-8)
        t = msg.timestamp
        times.append(t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6)
    steps = [round(b - a, 6) for a, b in zip(times, times[1:])]
    assert steps == [0.5] * (len(times) - 1)
    assert all(round(t * 2) == t * 2 for t in times)          # on half seconds of receiver UTC


def test_nmea_set_with_date_and_clock_offset(sim_factory):
    offset = 3.25
    sim, port = sim_factory(messages=("GGA", "GSA", "RMC", "VTG", "ZDA"), period_s=1.0,
                            clock_offset_s=offset, geoid_sep_m=-5.0)
    lines = read_lines(port, 15)
    kinds = [pynmea2.parse(ln.decode().strip(), check=True) for ln in lines]
    zda = [m for m in kinds if isinstance(m, pynmea2.ZDA)]
    gga = [m for m in kinds if isinstance(m, pynmea2.GGA)]
    assert zda and gga
    assert (zda[0].year, zda[0].month, zda[0].day) == (2006, 11, 20)
    assert gga[0].gps_qual == 1
    assert float(gga[0].altitude) == pytest.approx(sim.world.site.height_m + 5.0, abs=1e-3)
    # Receiver UTC = start + world time of the epoch + offset, for every line sent.
    for sent in sim.sent:
        if math.isnan(sent.t_epoch_s):
            continue
        msg = pynmea2.parse(sent.raw.decode().strip(), check=True)
        if not hasattr(msg, "timestamp"):
            continue
        t = msg.timestamp
        sod = t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6
        want = (START.timestamp() + sent.t_epoch_s + offset) % 86400
        assert sod == pytest.approx(want, abs=1e-6)


def test_no_fix_epochs_send_empty_pos_and_gga_quality_0(sim_factory):
    sim, port = sim_factory(messages=("POS", "GGA"), period_s=0.5, source=OutageAntenna(0, 1e9))
    lines = read_lines(port, 6)
    for raw in lines:
        msg = pynmea2.parse(raw.decode().strip(), check=True)
        if raw.startswith(b"$PASHR,POS"):
            assert msg.data[5:20].count("") >= 13 and msg.data[-1] == "ZX02"   # position empty
        else:
            assert msg.gps_qual == 0 and msg.lat == ""


def test_query_position_and_rid(sim_factory):
    sim, port = sim_factory(messages=())
    port.write(b"$PASHQ,POS\r\n")
    pos = port.readline()
    assert pos.startswith(b"$PASHR,POS,") and pynmea2.parse(pos.decode().strip(), check=True)
    port.write(sentence("PASHQ,RID"))
    rid = port.readline()
    assert rid.startswith(b"$PASHR,RID,") and pynmea2.parse(rid.decode().strip(), check=True)


def test_rid_can_be_unanswered(sim_factory):
    sim, port = sim_factory(messages=(), rid_reply=False)
    port.write(b"$PASHQ,RID\r\n")
    assert port.readline() == NAK


def test_faults_corrupt_lines_and_insert_garbage(sim_factory):
    sim, port = sim_factory(messages=("POS",), period_s=0.5,
                            faults=GpsFaults(corrupt_line_rate=0.5, garbage_rate=0.5), seed=4)
    deadline = time.monotonic() + 10
    while len(sim.sent) < 30 and time.monotonic() < deadline:
        time.sleep(0.05)
    corrupted = [s for s in sim.sent if s.corrupted]
    assert 0 < len(corrupted) < len(sim.sent)
    for s in corrupted:
        with pytest.raises(pynmea2.ChecksumError):
            pynmea2.parse(s.raw.decode("latin-1").strip(), check=True)
