"""GPS drivers at the pyserial edge: literal bytes written, canned receiver lines read
(labkit.testing.ProtocolScript). Checksums in the literals were worked with the XOR rule the
reference's ACK*3D / NAK*30 fix."""
from __future__ import annotations

import math
import time

import pytest

from labkit.core.errors import GpsError, GpsTimeout, LinkLost
from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.nmea_codec import ACK, NAK, KNOT_MPS, checksum, parse_line
from labkit.instruments.nmea_gps import NmeaGps
from labkit.testing import ProtocolScript

POS_FIX = (b"$PASHR,POS,0,08,133014.50,2312.679385,S,04551.550566,W,+0641.200,,090.0,010.0,"
           b"+005.0,01.8,01.0,01.5,,ZX02*1D\r\n")
POS_EMPTY = b"$PASHR,POS,0,02,133015.00,,,,,,,,,,,,,,ZX02*0D\r\n"
POS_BAD_FIELD = (b"$PASHR,POS,0,08,133016.00,23x2.679385,S,04551.550566,W,+0641.200,,000.0,000.0,"
                 b"+000.0,01.8,01.0,01.5,,ZX02*5E\r\n")
RID = b"$PASHR,RID,UZ,12,ZX02,----,BC03*09\r\n"

EPOCH_1 = (b"$GPGGA,133014.00,2312.67938,S,04551.55057,W,1,08,1.0,646.200,M,-5.000,M,,*76\r\n"
           b"$GPGSA,A,3,01,03,07,11,,,,,,,,,1.8,1.0,1.5*3B\r\n"
           b"$GPRMC,133014.00,A,2312.67938,S,04551.55057,W,3.89,0.0,201106,,,A*65\r\n"
           b"$GPVTG,0.0,T,,M,3.89,N,7.20,K,A*0A\r\n"
           b"$GPZDA,133014.00,20,11,2006,00,00*64\r\n")
EPOCH_2 = (b"$GPGGA,133015.00,2312.67938,S,04551.55057,W,1,08,1.0,646.200,M,-5.000,M,,*77\r\n"
           b"$GPGSV,1,1,04,01,40,083,46,03,17,308,41,07,07,344,39,11,25,045,44*75\r\n"
           b"$GPGSA,A,3,01,03,07,11,,,,,,,,,1.8,1.0,1.5*3B\r\n"
           b"$GPRMC,133015.00,A,2312.67938,S,04551.55057,W,3.89,0.0,201106,,,A*64\r\n"
           b"$GPVTG,0.0,T,,M,3.89,N,7.20,K,A*0A\r\n")
EPOCH_NO_FIX = (b"$GPGGA,133016.00,,,,,0,03,,,,,,,*4D\r\n"
                b"$GPGSA,A,1,,,,,,,,,,,,,,,*1E\r\n"
                b"$GPRMC,133016.00,V,,,,,,,201106,,,N*7F\r\n")


def z12(script, **kw) -> AshtechZ12:
    kw.setdefault("timeout_s", 0.3)
    g = AshtechZ12("script", serial_factory=script.serial_factory, **kw)
    g.open()
    return g


def stream(gps, script, feed: bytes = b"", max_s: float = 60.0):
    """Stream until the script has nothing unread, then stop; returns the chunks."""
    chunks = []
    gps.start_stream(chunks.append)
    if feed:
        script.feed(feed)
    end = time.monotonic() + max_s
    # until every byte the port handed over has come back as a chunk (however long a busy
    # machine makes the reader take), not for a guess at how long that is
    while (script.unread or sum(len(c.raw) for c in chunks) < script.taken) \
            and time.monotonic() < end:
        time.sleep(0.01)
    gps.stop_stream()
    return chunks


def test_checksum_matches_the_reference_replies():
    assert ACK == b"$PASHR,ACK*3D\r\n" and NAK == b"$PASHR,NAK*30\r\n"
    assert checksum("PASHR,ACK") == 0x3D and checksum("PASHR,NAK") == 0x30


def test_configure_sends_the_three_commands_without_checksum():
    script = ProtocolScript([(b"$PASHS,NME,ALL,A,OFF\r\n", ACK),
                             (b"$PASHS,NME,PER,0.5\r\n", ACK),
                             (b"$PASHS,NME,POS,A,ON\r\n", ACK)])
    g = z12(script)
    g.configure(0.5, ["POS"])
    script.assert_done()
    assert g.period_s == 0.5 and g.messages == ("POS",)


def test_configure_with_checksum_on_port_b():
    script = ProtocolScript([(b"$PASHS,NME,ALL,B,OFF*53\r\n", ACK),
                             (b"$PASHS,NME,PER,1*45\r\n", ACK),
                             (b"$PASHS,NME,POS,B,ON*10\r\n", ACK),
                             (b"$PASHS,NME,GGA,B,ON*1D\r\n", ACK)])
    g = z12(script, receiver_port="B", command_checksum=True)
    g.configure(1.0, ["POS", "GGA"])
    script.assert_done()


def test_nak_names_the_command():
    script = ProtocolScript([(b"$PASHS,NME,ALL,A,OFF\r\n", ACK),
                             (b"$PASHS,NME,PER,0.5\r\n", NAK)])
    g = z12(script)
    with pytest.raises(GpsError, match=r"rejected '\$PASHS,NME,PER,0.5' \(\$PASHR,NAK\)"):
        g.configure(0.5, ["POS"])
    script.assert_done()


def test_no_reply_times_out_naming_the_command():
    script = ProtocolScript([(b"$PASHS,NME,ALL,A,OFF\r\n", b"")])
    g = z12(script, timeout_s=0.1)
    with pytest.raises(GpsTimeout, match=r"no \$PASHR,ACK or NAK to '\$PASHS,NME,ALL,A,OFF'"):
        g.configure(0.5, ["POS"])


def test_streaming_lines_before_the_ack_are_read_past():
    script = ProtocolScript([(b"$PASHS,NME,ALL,A,OFF\r\n", POS_FIX + b"\x00\xff" + ACK),
                             (b"$PASHS,NME,PER,0.5\r\n", POS_FIX[:40] + ACK),
                             (b"$PASHS,NME,POS,A,ON\r\n", ACK)])
    z12(script).configure(0.5, ["POS"])
    script.assert_done()


@pytest.mark.parametrize("period_s", [0.25, 0.7, 1000.0, 0.0])
def test_bad_period_is_refused_before_anything_is_sent(period_s):
    script = ProtocolScript([])
    with pytest.raises(GpsError, match="0.5 to 999.5 s"):
        z12(script).configure(period_s, ["POS"])
    assert script.written == b""


def test_unknown_message_is_refused():
    with pytest.raises(GpsError, match="messages must be some of"):
        z12(ProtocolScript([])).configure(0.5, ["POS", "GSV"])


def test_pos_stream_counts_bad_lines_keeps_them_raw_and_records_no_fix():
    bad = POS_FIX.replace(b"*1D", b"*1E")
    no_sum = POS_FIX.replace(b"*1D", b"")
    garbage = b"\x00\x13noise"
    feed = garbage + POS_FIX + bad + b"\xff" + POS_EMPTY + no_sum + POS_BAD_FIELD + POS_FIX[:50]
    script = ProtocolScript([(None, feed)])
    g = z12(script)
    chunks = stream(g, script)
    lines = [ln for c in chunks for ln in c.lines]
    epochs = [e for c in chunks for e in c.epochs]
    assert b"".join(ln.raw for ln in lines) == feed            # every byte kept, in order
    assert [ln.status for ln in lines] == ["garbage", "good", "bad-checksum", "garbage", "good",
                                           "bad-checksum", "malformed", "partial"]
    assert lines[2].raw == bad
    s = g.stats
    assert (s.good_lines, s.bad_lines, s.skipped_bytes) == (2, 4, len(garbage) + 1)
    assert (s.fixes, s.no_fix) == (1, 1)
    fix, empty = (e.fix for e in epochs)
    assert fix.has_fix and fix.firmware == "ZX02" and fix.n_sats == 8
    assert fix.utc_sod_s == 13 * 3600 + 30 * 60 + 14.5
    assert fix.lat_deg == pytest.approx(-(23 + 12.679385 / 60), abs=1e-12)
    assert fix.lon_deg == pytest.approx(-(45 + 51.550566 / 60), abs=1e-12)
    assert fix.h_m == 641.2 and (fix.pdop, fix.hdop, fix.vdop) == (1.8, 1.0, 1.5)
    # course 090.0, 10.0 knots, +005.0 dm/s up (the default unit)
    assert fix.vel_ned_mps == pytest.approx((0.0, 10 * KNOT_MPS, -0.5), abs=1e-12)
    assert not empty.has_fix and math.isnan(empty.lat_deg) and empty.n_sats == 2
    assert empty.utc_sod_s == 48615.0 and empty.firmware == "ZX02"
    assert epochs[0].first_line_index == 1 and epochs[0].first_line_nbytes == len(POS_FIX)


def test_vertical_velocity_unit_is_configuration():
    script = ProtocolScript([(None, POS_FIX)])
    g = z12(script, vertical_velocity_unit="m/s")
    (chunk,) = [c for c in stream(g, script) if c.epochs]
    assert chunk.epochs[0].fix.vel_ned_mps[2] == -5.0


def test_firmware_field_is_text_not_pynmea2s_integer_station_id():
    s = parse_line(POS_FIX)
    assert s.good and s.kind == "POS" and s.fields[-1] == "ZX02"


def test_identify_by_rid():
    script = ProtocolScript([(b"$PASHQ,RID\r\n", RID)])
    ident = z12(script).identify()
    script.assert_done()
    assert ident.kind == "ashtech" and ident.firmware == "ZX02"
    assert ident.details["rid"] == ["UZ", "12", "ZX02", "----", "BC03"]


def test_identify_falls_back_to_a_queried_pos_line():
    script = ProtocolScript([(b"$PASHQ,RID\r\n", NAK), (b"$PASHQ,POS\r\n", POS_EMPTY)])
    ident = z12(script).identify()
    script.assert_done()
    assert ident.firmware == "ZX02" and ident.details["has_fix"] is False


def test_identify_without_rid_query():
    script = ProtocolScript([(b"$PASHQ,POS\r\n", POS_FIX)])
    assert z12(script, rid_query=False).identify().firmware == "ZX02"
    script.assert_done()


def test_nmea_epochs_are_assembled_by_utc_time():
    feed = EPOCH_1 + b"junk\r\n" + EPOCH_2 + EPOCH_NO_FIX
    script = ProtocolScript([(None, feed)])
    g = NmeaGps("script", serial_factory=script.serial_factory,
                messages=("GGA", "GSA", "RMC", "VTG", "ZDA"))
    g.open()
    epochs = [e for c in stream(g, script) for e in c.epochs]
    assert [e.fix.utc_sod_s for e in epochs] == [48614.0, 48615.0, 48616.0]
    a, b, c = (e.fix for e in epochs)
    assert a.sentences == ("GGA", "GSA", "RMC", "VTG", "ZDA")
    assert a.utc_date.isoformat() == "2006-11-20" and b.utc_date.isoformat() == "2006-11-20"
    assert a.h_m == pytest.approx(641.2, abs=1e-9)              # MSL 646.2 + separation -5.0
    assert (a.pdop, a.hdop, a.vdop, a.n_sats, a.solution_type) == (1.8, 1.0, 1.5, 8, 0)
    assert a.vel_ned_mps[0] == pytest.approx(3.89 * KNOT_MPS) and math.isnan(a.vel_ned_mps[2])
    assert b.has_fix and "ZDA" not in b.sentences
    assert not c.has_fix and math.isnan(c.lat_deg) and c.n_sats == 3
    assert (g.stats.fixes, g.stats.no_fix) == (2, 1)
    assert g.stats.skipped_bytes == len(b"junk\r\n")


def test_nmea_identify_reports_what_was_heard():
    script = ProtocolScript([(None, EPOCH_1)])
    g = NmeaGps("script", serial_factory=script.serial_factory, listen_s=0.5)
    g.open()
    ident = g.identify()
    assert ident.details["talkers"] == ["GP"]
    assert set(ident.details["sentences"]) >= {"GGA", "GSA", "RMC"}


def test_nmea_identify_on_a_silent_port_is_a_clear_error():
    g = NmeaGps("script", serial_factory=ProtocolScript([]).serial_factory, listen_s=0.1)
    g.open()
    with pytest.raises(GpsTimeout, match="no NMEA sentence"):
        g.identify()


def test_silence_while_streaming_is_a_lost_link():
    script = ProtocolScript([])
    g = z12(script, link_timeout_s=0.1)
    errors = []
    g.start_stream(lambda c: None, on_error=errors.append)
    end = time.monotonic() + 5
    while g.error is None and time.monotonic() < end:
        time.sleep(0.01)
    g.stop_stream()
    assert isinstance(g.error, LinkLost) and errors == [g.error]
    assert "no data for 0.1 s" in str(g.error)


def test_a_failing_consumer_stops_the_stream_once():
    script = ProtocolScript([(None, POS_FIX * 3)])
    g = z12(script)

    def boom(chunk):
        raise RuntimeError("disk full")
    g.start_stream(boom)
    end = time.monotonic() + 5
    while g.error is None and time.monotonic() < end:
        time.sleep(0.01)
    g.stop_stream()
    assert isinstance(g.error, RuntimeError)


# ------------------------------------------------------------------------ clock accounting

class CountingClock:
    """The wall clock, recording what the driver tells it about the link (note_io)."""

    def __init__(self, script):
        from labkit.core.clock import RealClock
        self._clock, self.script, self.events = RealClock(), script, []
        self.virtual, self.speed = False, 1.0

    def __getattr__(self, name):
        return getattr(self._clock, name)

    def note_io(self, link, tx=0, rx=0, closed=False):
        # what the instrument had received when the driver said it was about to write
        self.events.append((link, tx, rx, closed, len(self.script.written)))


def test_stale_bytes_are_discarded_before_a_command_and_counted():
    # An ACK left in the port from before must not pass for the answer to this command.
    script = ProtocolScript([(None, ACK), (b"$PASHS,NME,PER,0.5\r\n", NAK)])
    clock = CountingClock(script)
    g = z12(script, clock=clock)
    with pytest.raises(GpsError, match=r"rejected '\$PASHS,NME,PER,0.5'"):
        g.set("PASHS,NME,PER,0.5")
    script.assert_done()
    rx = [e for e in clock.events if e[2]]
    assert sum(e[2] for e in rx) == len(ACK) + len(NAK)     # every byte read was told
    assert all(e[0] == "gps" for e in clock.events)


def test_the_clock_hears_of_a_write_before_the_instrument_gets_it():
    script = ProtocolScript([(b"$PASHS,NME,ALL,A,OFF\r\n", ACK), (b"$PASHS,NME,PER,0.5\r\n", ACK),
                             (b"$PASHS,NME,POS,A,ON\r\n", ACK)])
    clock = CountingClock(script)
    z12(script, clock=clock).configure(0.5, ["POS"])
    tx = [e for e in clock.events if e[1]]
    assert [e[1] for e in tx] == [22, 20, 21]
    # told before the write: the instrument had only the earlier commands
    assert [e[4] for e in tx] == [0, 22, 42]
    assert sum(e[2] for e in clock.events) == 3 * len(ACK)


def test_a_stream_tells_the_clock_every_byte_and_close_lets_go_of_the_link():
    script = ProtocolScript([(None, POS_FIX + POS_EMPTY)])
    clock = CountingClock(script)
    g = z12(script, clock=clock)
    chunks = stream(g, script)
    g.close()
    assert sum(e[2] for e in clock.events) == len(POS_FIX + POS_EMPTY)
    assert clock.events[-1][3] is True                     # closed: nothing more will be read
    assert all(c.t_s >= 0 for c in chunks)
