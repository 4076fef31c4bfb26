"""The ACL3000 driver at the protocol level: the literal bytes it writes and the canned replies it
reads, in both framings, through labkit.testing's scripted pyvisa resource manager (the edge
labkit does not own). A TCP reply is `tcp_reply(text, code)` (two 32-bit words then the text);
a GPIB command gets no reply and is followed by the error-queue query."""
import math

import pytest

from labkit.core.axes import AxisLimits, full_envelope
from labkit.core.errors import AclError, EnvelopeError, LinkLost, TableError, TableFault
from labkit.instruments.acutrol import Acl3000
from labkit.instruments.protocols import TableState
from labkit.testing import StepClock, ProtocolScript, ScriptedResource, ScriptedResourceManager, tcp_reply

DEFAULT_AXES = full_envelope()
TCP_RES, GPIB_RES = "TCPIP0::127.0.0.1::9878::SOCKET", "GPIB0::1::INSTR"
ERR_Q = b":Query:Error?\n"
NO_ERROR = b'0,"No error"\n'


FakeClock = StepClock


def cmd(framing, line: bytes, code=0, text=""):
    """A command line and the controller's acknowledgement in this framing."""
    if framing == "tcp":
        return [(line, tcp_reply(text or "OK", code))]
    queued = NO_ERROR if code == 0 else f'{code},"{text}"\n'.encode()
    return [(line, b""), (ERR_Q, queued)]


def ask(framing, line: bytes, reply: str):
    return [(line, tcp_reply(reply) if framing == "tcp" else reply.encode() + b"\n")]


def cmds(framing, *lines):
    return [x for line in lines for x in cmd(framing, line)]


def make(framing, pairs=(), axes=DEFAULT_AXES, rm=None, **kw):
    script = ProtocolScript(list(pairs))
    drv = Acl3000(TCP_RES if framing == "tcp" else GPIB_RES, framing=framing, axes=axes,
                  clock=kw.pop("clock", FakeClock()),
                  resource_manager=rm(script) if rm else script.resource_manager(), **kw)
    drv.open()
    return drv, script


class DeadResource(ScriptedResource):
    def write_raw(self, data):
        raise ConnectionResetError("connection reset by peer")


class DeadRM(ScriptedResourceManager):
    def open_resource(self, resource, **kwargs):
        return DeadResource(self.script, kwargs)


class RefusingRM:
    def open_resource(self, resource, **kwargs):
        raise Exception("could not connect: error_timeout")


FRAMINGS = pytest.mark.parametrize("framing", ["tcp", "gpib"])


@FRAMINGS
def test_open_sets_the_terminations_of_the_framing(framing):
    script = ProtocolScript([])
    rm = script.resource_manager()
    drv = Acl3000(TCP_RES, framing=framing, resource_manager=rm)
    drv.open()
    (_, kw), = rm.opened
    assert kw["read_termination"] == ("\n" if framing == "gpib" else None)
    assert kw["write_termination"] == "\n" and kw["timeout"] == 2000
    inst = drv._inst
    drv.close()
    assert inst.closed


@FRAMINGS
@pytest.mark.parametrize("call,expected", [
    (lambda d: d.lockout(True), [b":Util:Lock ON\n"]),
    (lambda d: d.lockout(False), [b":Util:Lock OFF\n"]),
    (lambda d: d.reset_faults(), [b":Int:Reset\n"]),
    (lambda d: d.servo(["outer", "inner"], True), [b":Mode:Off 1;Off 3\n", b":Int:Close 1;Close 3\n"]),
    (lambda d: d.servo(["middle"], False), [b":Mode:Off 2\n", b":Int:Open 2\n"]),
    (lambda d: d.move_to({"outer": 10.5, "inner": -3.0}), [b":Dem:Pos 1,10.5;Pos 3,-3;:Mode:Pos 1;Pos 3\n"]),
    (lambda d: d.move_by({"middle": 5.25}), [b":Dem:Delta 2,5.25;:Mode:Pos 2\n"]),
    (lambda d: d.set_rate("outer", 6.0), [b":Dem:Rate 1,6;:Mode:Rate 1\n"]),
    (lambda d: d.set_rate("outer", -0.0001234), [b":Dem:Rate 1,-0.000123;:Mode:Rate 1\n"]),
    (lambda d: d.sine("inner", 1.0, 0.5, 90.0), [b":Dem:Osc 3,1,0.5,90;:Mode:Synth 3\n"]),
    (lambda d: d.stop(), [b":Mode:Off 1;Off 2;Off 3\n"]),
    (lambda d: d.stop(["middle"]), [b":Mode:Off 2\n"]),
    (lambda d: d.set_limits("outer", "rate", 100.0, 50.0), [b":Limit 1,R,100,50\n"]),
    (lambda d: d.set_limits("inner", "P", 200.0, 300.0, jerk=1000.0), [b":Limit 3,P,200,300,1000\n"]),
])
def test_commands_write_the_expected_lines(framing, call, expected):
    drv, script = make(framing, cmds(framing, *expected))
    assert call(drv) is None
    script.assert_done()


@FRAMINGS
def test_queries_read_canned_replies(framing):
    a = lambda line, reply: ask(framing, line, reply)   # noqa: E731
    drv, script = make(framing, [
        *a(b"*IDN?\n", "ACUTRONIC,ACL3000,1234,5.6"),
        *a(b":Query:System?\n", "3,1,2,3"),
        *a(b":Int? 2\n", "Fault"),
        *a(b":Mode? 1\n", "P"),
        *a(b":Read:Pos? 1;Pos? 2;Pos? 3\n", "10.0001;44.1250;0.0001"),
        *a(b":Read:Rate? 1;Rate? 2;Rate? 3\n", "6.000000;0.000000;-1.500000"),
        *a(b":Read:Acc? 1;Acc? 2;Acc? 3\n", "0;1.25;-2"),
        *a(b":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3\n", "1;2;3;4;5;6"),   # one round trip
    ])
    assert drv.identify() == "ACUTRONIC,ACL3000,1234,5.6"
    assert drv.query_axes() == [1, 2, 3]
    assert drv.interlock_state("middle") == "fault"
    assert drv.mode("outer") == "position"
    assert drv.read_positions() == {"outer": 10.0001, "middle": 44.125, "inner": 0.0001}
    assert drv.read_rates() == {"outer": 6.0, "middle": 0.0, "inner": -1.5}
    assert drv.read_accelerations() == {"outer": 0.0, "middle": 1.25, "inner": -2.0}
    state = drv.read()
    assert isinstance(state, TableState)
    assert state.position_deg == {"outer": 1, "middle": 2, "inner": 3}
    assert state.rate_dps == {"outer": 4, "middle": 5, "inner": 6}
    script.assert_done()


@FRAMINGS
def test_start_checks_axes_then_sends_the_start_sequence(framing):
    drv, script = make(framing, ask(framing, b":Query:System?\n", "3,1,2,3") + cmds(
        framing, b"*CLS\n", b":Util:Lock ON\n", b":Util:Form Float\n", b":Int:Reset\n",
        b":Mode:Off 1;Off 2;Off 3\n"))
    drv.start()
    script.assert_done()
    drv2, script2 = make(framing, ask(framing, b":Query:System?\n", "2,1,2"))
    with pytest.raises(TableError, match="inner"):
        drv2.start()
    script2.assert_done()                    # and nothing after the axis query


@FRAMINGS
def test_query_limits_parses_absolute_and_per_mode_limits(framing):
    reply = "500,275,10000,-1.0E+38,1.0E+38,550;" + ";".join(f"{10 * i},{i},0" for i in range(1, 7))
    drv, script = make(framing, ask(
        framing, b":Limit:Abs? 1;:Limit? 1,P;Limit? 1,R;Limit? 1,A;Limit? 1,S;Limit? 1,T;Limit? 1,O\n", reply))
    lim = drv.query_limits("outer")
    script.assert_done()
    assert lim["rate_dps"] == 500 and lim["vtrip_dps"] == 550
    assert lim["position_min_deg"] is None and lim["position_max_deg"] is None
    assert lim["modes"]["R"] == {"rate_dps": 20.0, "accel_dps2": 2.0, "jerk_dps3": 0.0}


POLL_13 = (b":Int? 1;Int? 3;:Mode? 1;Mode? 3;:Dem:Pos? 1;Pos? 3;:Read:Pos? 1;Pos? 3;Rate? 1;Rate? 3;"
           b":Stat:CSR? A1DYN,8;CSR? A3DYN,8\n")
POLL_2 = b":Int? 2;:Mode? 2;:Dem:Pos? 2;:Read:Pos? 2;Rate? 2;:Stat:CSR? A2DYN,8\n"


@FRAMINGS
def test_wait_in_position_polls_one_line_and_sleeps_on_the_clock(framing):
    drv, script = make(framing, cmds(framing, b":Dem:Pos 1,10;Pos 3,350;:Mode:Pos 1;Pos 3\n") + [
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;9.5;-10.2;3;-4;0;0"),
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;10;-10.0004;0;0.002;0;1"),  # bit unset on 1
        # continuous axis: 350 and -10 are the same place
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;10.0002;-9.9996;0.001;-0.002;1;1"),
    ], poll_s=0.25)
    drv.move_to({"outer": 10.0, "inner": 350.0})
    drv.wait_in_position()
    script.assert_done()
    assert drv.clock.sleeps == [0.25, 0.25]


@FRAMINGS
def test_wait_in_position_times_out_in_clock_seconds(framing):
    drv, script = make(framing, cmds(framing, b":Dem:Pos 2,5;:Mode:Pos 2\n")
                       + ask(framing, POLL_2, "Close;Position;5;1;2;0") * 7, poll_s=0.5)
    drv.move_to({"middle": 5.0})
    with pytest.raises(TableError, match="not in position after 3"):
        drv.wait_in_position(timeout_s=3.0)
    script.assert_done()                     # polls at 0, 0.5, ..., 3.0 clock seconds
    assert drv.clock.t == pytest.approx(3.0)


@FRAMINGS
def test_wait_in_position_reports_a_fault(framing):
    drv, script = make(framing, cmds(framing, b":Dem:Pos 2,5;:Mode:Pos 2\n")
                       + ask(framing, POLL_2, "Fault;Abort;5;1;0;1"))
    drv.move_to({"middle": 5.0})
    with pytest.raises(TableFault, match="middle"):
        drv.wait_in_position()
    script.assert_done()


@FRAMINGS
def test_wait_rate_steady_needs_the_rate_held_for_settle_time(framing):
    rates = [0.5, 5.0, 5.995, 6.004, 6.1, 6.0, 6.0, 6.0, 6.0, 6.0]
    # within 0.01 from poll 3, broken at poll 5 (6.1), steady from poll 6 to poll 10 (1 s later)
    drv, script = make(framing, [x for r in rates for x in ask(framing, b":Int? 1;:Read:Rate? 1\n", f"Close;{r}")],
                       poll_s=0.25)
    drv.wait_rate_steady("outer", 6.0, settle_s=1.0)
    script.assert_done()
    drv2, _ = make(framing, ask(framing, b":Int? 1;:Read:Rate? 1\n", "Close;3.0") * 6, poll_s=1.0)
    with pytest.raises(TableError, match="not steady"):
        drv2.wait_rate_steady("outer", 6.0, timeout_s=5.0)
    drv3, _ = make(framing, ask(framing, b":Int? 1;:Read:Rate? 1\n", "Open;3.0"))
    with pytest.raises(TableError, match="open"):
        drv3.wait_rate_steady("outer", 6.0)


def test_tcp_error_reply_raises_acl_error_with_the_controller_text():
    drv, script = make("tcp", [(b":Dem:Rate 1,6;:Mode:Rate 1\n",
                                b"\x23\xff\xff\xff\x2c\x00\x00\x00outer axis interlock is open: close it first")])
    with pytest.raises(AclError) as e:
        drv.set_rate("outer", 6.0)
    assert e.value.code == -221 and e.value.text == "outer axis interlock is open: close it first"
    assert e.value.command == ":Dem:Rate 1,6;:Mode:Rate 1" and e.value.resource == drv.resource


def test_tcp_error_without_text_asks_the_controller_for_it():
    drv, script = make("tcp", [(b":Int:Reset\n", tcp_reply("", -300)),
                               (b":Query:Error? -300\n", tcp_reply('"Device-specific error"'))])
    with pytest.raises(AclError) as e:
        drv.reset_faults()
    assert e.value.text == "Device-specific error"
    script.assert_done()


def test_gpib_error_comes_from_the_error_queue():
    drv, script = make("gpib", [(b":Mode:Off 1\n", b""), (ERR_Q, NO_ERROR),
                                (b":Int:Close 1\n", b""), (ERR_Q, b'-300,"outer axis fault latched"\n')])
    with pytest.raises(AclError) as e:
        drv.servo(["outer"], True)
    assert e.value.code == -300 and e.value.text == "outer axis fault latched"
    script.assert_done()


def test_gpib_refused_query_times_out_and_names_the_queued_error():
    drv, script = make("gpib", [(b":Int? 1\n", b""), (ERR_Q, b'-224,"axis 1 is not present"\n')])
    with pytest.raises(AclError, match="not present"):
        drv.interlock_state("outer")
    script.assert_done()


# --- TCP framing variants: the reader takes any of them without configuration -----------------

SYSTEM = b":Query:System?\n"


@pytest.mark.parametrize("first,second", [
    # (reply to :Query:System?, reply to *IDN?) as the controller might frame them
    (b"\x00\x00\x00\x00\x07\x00\x00\x003,1,2,3", b"\x00\x00\x00\x00\x03\x00\x00\x00A,B"),         # bare text
    (b"\x00\x00\x00\x00\x08\x00\x00\x003,1,2,3\x00", b"\x00\x00\x00\x00\x04\x00\x00\x00A,B\x00"),  # NUL counted
    (b"\x00\x00\x00\x00\x07\x00\x00\x003,1,2,3\x00", b"\x00\x00\x00\x00\x03\x00\x00\x00A,B\x00"),  # NUL after
    (b"\x00\x00\x00\x00\x08\x00\x00\x003,1,2,3\r", b"\x00\x00\x00\x00\x04\x00\x00\x00A,B\r"),      # CR
    (b"\x00\x00\x00\x00\x08\x00\x00\x003,1,2,3\n", b"\x00\x00\x00\x00\x04\x00\x00\x00A,B\n"),      # LF
    (b"\x00\x00\x00\x00\x09\x00\x00\x003,1,2,3\r\n", b"\x00\x00\x00\x00\x05\x00\x00\x00A,B\r\n"),  # CRLF
    (b"\x00\x00\x00\x00\x00\x00\x00\x073,1,2,3", b"\x00\x00\x00\x00\x00\x00\x00\x03A,B"),         # big-endian
    (b"\x00\x00\x00\x00\x00\x00\x00\x083,1,2,3\x00", b"\x00\x00\x00\x00\x00\x00\x00\x04A,B\x00"),  # both
])
def test_tcp_reply_framings_are_all_read(first, second):
    drv, script = make("tcp", [(SYSTEM, first), (b"*IDN?\n", second)])
    assert drv.query_axes() == [1, 2, 3]
    assert drv.identify() == "A,B"             # the variant learnt at the first reply holds
    script.assert_done()
    assert script.unread == 0                  # an uncounted NUL is consumed every time


def test_tcp_error_code_is_read_in_the_byte_order_the_length_shows():
    drv, script = make("tcp", [(b":D:P 1\n", b"\xff\xff\xff\x93\x00\x00\x00\x04bad\x00")])
    with pytest.raises(AclError) as e:
        drv._command([":D:P 1"])
    assert e.value.code == -109 and e.value.text == "bad"
    assert drv.framing_seen.byteorder == "big"


@pytest.mark.parametrize("reply,why,raw", [
    (b"3,1,2,3\n", "no plausible", b"3,1,2,3\n"),                      # no header at all
    (b"\x00\x00\x01\x00\x00\x01\x00\x00OK", "no plausible",            # neither order fits
     b"\x00\x00\x01\x00\x00\x01\x00\x00"),
    (b"\x00\x00\x00\x00\x07\x00\x00\x003,1\x002,3", "control",         # a NUL inside the text
     b"\x00\x00\x00\x00\x07\x00\x00\x003,1\x002,3"),
    (b"\x00\x00\x00\x00\x09\x00\x00\x003,1,2,3\n\r", "control",       # not one of the endings
     b"\x00\x00\x00\x00\x09\x00\x00\x003,1,2,3\n\r"),
])
def test_tcp_implausible_reply_is_refused_with_its_raw_bytes(reply, why, raw):
    drv, script = make("tcp", [(SYSTEM, reply)])
    with pytest.raises(TableError, match=why) as e:
        drv.query_axes()
    assert f"raw bytes {raw!r}" in str(e.value)
    assert drv._stale                           # the next line starts on a fresh connection


def test_tcp_garbage_after_the_counted_text_is_refused():
    drv, script = make("tcp", [(SYSTEM, tcp_reply("3,1,2,3") + b"X")])
    with pytest.raises(TableError, match=r"after the counted text.*b'X'"):
        drv.query_axes()


def test_tcp_uncounted_nul_missing_later_is_refused():
    drv, script = make("tcp", [(SYSTEM, tcp_reply("3,1,2,3") + b"\x00"), (b"*IDN?\n", tcp_reply("A,B") + b"Z")])
    drv.query_axes()
    with pytest.raises(TableError, match=r"expected b'\\x00'.*A,BZ"):
        drv.identify()


@pytest.mark.parametrize("ending", [b"\n", b"\r\n", b"\x00\n", b"\x00\r\n"])
def test_gpib_reply_endings_are_all_read(ending):
    drv, script = make("gpib", [(SYSTEM, b"3,1,2,3" + ending), (b"*IDN?\n", b"A,B" + ending)])
    assert drv.query_axes() == [1, 2, 3] and drv.identify() == "A,B"
    script.assert_done()


def test_gpib_nul_after_the_lf_is_skipped_at_the_next_reply():
    drv, script = make("gpib", [(SYSTEM, b"3,1,2,3\n\x00"), (b":Util:Lock ON\n", b""),
                                (ERR_Q, b'0,"No error"\n\x00'), (b"*IDN?\n", b"A,B\n\x00")])
    assert drv.query_axes() == [1, 2, 3]
    drv.lockout(True)
    assert drv.identify() == "A,B"
    script.assert_done()


# --- envelope -------------------------------------------------------------------------------

LIMITED = {"outer": AxisLimits(number=1, max_rate_dps=50.0, max_accel_dps2=100.0),
           "middle": AxisLimits(number=2, max_rate_dps=60.0, max_accel_dps2=100.0,
                                position_min_deg=-90.0, position_max_deg=90.0),
           "inner": AxisLimits(number=3, max_rate_dps=80.0, max_accel_dps2=200.0)}


@FRAMINGS
@pytest.mark.parametrize("call,match", [
    (lambda d: d.move_to({"middle": 95.0}), "middle.*95.*90"),
    (lambda d: d.move_to({"middle": -91.0}), "below"),
    (lambda d: d.move_to({"outer": math.nan}), "finite"),
    (lambda d: d.move_to({"yaw": 1.0}), "unknown axis 'yaw'"),
    (lambda d: d.set_rate("outer", 50.5), "outer.*50.5.*50"),
    (lambda d: d.set_rate("inner", -81.0), "inner"),
    (lambda d: d.sine("inner", 10.0, 1.0, 0.0), "acceleration"),     # 10 (2 pi)^2 = 395 > 200
    (lambda d: d.sine("outer", 10.0, 1.0, 0.0), "rate"),             # 62.8 > 50
    (lambda d: d.sine("outer", -1.0, 1.0, 0.0), "amplitude"),
    (lambda d: d.move_by({"outer": 181.0}), "180"),
    (lambda d: d.set_limits("outer", "R", 51.0, 10.0), "rate"),
    (lambda d: d.set_limits("outer", "R", 10.0, 101.0), "acceleration"),
    (lambda d: d.set_limits("outer", "R", 0.0, 10.0), "positive"),
])
def test_out_of_envelope_demands_write_nothing(framing, call, match):
    drv, script = make(framing, axes=LIMITED)
    with pytest.raises(EnvelopeError, match=match):
        call(drv)
    assert script.written == b"" and drv.sent == []


@FRAMINGS
def test_move_by_on_a_limited_axis_reads_the_position_first(framing):
    read = ask(framing, b":Read:Pos? 1;Pos? 2;Pos? 3\n", "0;80;0")
    drv, script = make(framing, read + read + cmds(framing, b":Dem:Delta 2,-20;:Mode:Pos 2\n"), axes=LIMITED)
    with pytest.raises(EnvelopeError, match="middle"):
        drv.move_by({"middle": 20.0})            # a read, no demand
    drv.move_by({"middle": -20.0})
    script.assert_done()


# --- safe stop and link failures ------------------------------------------------------------

END = [b":Mode:Off 1\n", b":Mode:Off 2\n", b":Mode:Off 3\n", b":Int:Open 1\n", b":Int:Open 2\n",
       b":Int:Open 3\n", b":Util:Lock OFF\n"]
READBACK = b":Mode? 1;Mode? 2;Mode? 3;:Int? 1;Int? 2;Int? 3\n"
SAFE = "Off;Off;Off;Open;Open;Open"


def readback(framing, reply=SAFE):
    return ask(framing, READBACK, reply)


@FRAMINGS
def test_safe_stop_sends_the_end_sequence_and_reads_every_axis_back(framing):
    drv, script = make(framing, cmds(framing, *END) + readback(framing)
                       + cmds(framing, *END) + readback(framing))
    report = drv.safe_stop()
    assert report.lines == tuple((line.decode().strip(), "ok") for line in END)
    assert report.confirmed and report.attempts == 1
    assert {a: (s.mode, s.interlock) for a, s in report.states.items()} == {
        a: ("off", "open") for a in ("outer", "middle", "inner")}
    assert drv._inst.timeout == 2000             # the short stop timeout is restored
    assert drv.safe_stop().confirmed             # idempotent
    script.assert_done()


def test_a_read_back_showing_an_axis_closed_repeats_the_stop_then_says_so():
    still = "Off;Rate;Off;Open;Close;Open"
    drv, script = make("tcp", cmds("tcp", *END) + readback("tcp", still)
                       + cmds("tcp", *END) + readback("tcp", still))
    report = drv.safe_stop()
    script.assert_done()
    assert not report.confirmed and report.attempts == 2
    assert report.unsafe_axes() == ["middle axis mode rate, interlock close"]


@FRAMINGS
def test_safe_stop_over_a_dead_link_never_raises_and_tries_every_step(framing):
    drv, script = make(framing, rm=DeadRM)
    drv._rm = RefusingRM()                       # the reconnect fails too
    report = drv.safe_stop()
    assert not report.confirmed and report.states == {}
    failed = [line for line, outcome in report.lines if outcome.startswith("failed")]
    assert failed[:len(END)] == [s.decode().strip() for s in END]
    assert drv.sent[0] == ":Mode:Off 1"


def test_safe_stop_over_a_silent_tcp_link_reconnects_once_and_keeps_going():
    # written, never answered: the first timeout reconnects and retries; later ones fail alone
    silent = [(END[0], b""), (END[0], b"")] + [(line, b"") for line in END[1:]] + [(READBACK, b"")]
    drv, script = make("tcp", silent + [(line, b"") for line in END] + [(READBACK, b"")])
    report = drv.safe_stop()
    script.assert_done()
    assert all(outcome.startswith("failed") and "no reply" in outcome
               for _, outcome in report.lines)
    assert not report.confirmed and drv._inst.timeout == 2000


def test_safe_stop_reports_refused_steps_and_continues():
    drv, script = make("tcp", cmd("tcp", END[0]) + cmd("tcp", END[1], -224, "axis 2 is not present")
                       + cmds("tcp", *END[2:]) + readback("tcp"))
    report = drv.safe_stop()
    assert report.lines[1][0] == ":Mode:Off 2" and "not present" in report.lines[1][1]
    assert report.lines[6] == (":Util:Lock OFF", "ok") and report.confirmed
    script.assert_done()


def test_safe_stop_without_an_open_link_opens_it_and_never_raises():
    script = ProtocolScript(cmds("tcp", *END) + readback("tcp"))
    drv = Acl3000(TCP_RES, resource_manager=script.resource_manager(), clock=FakeClock())
    assert drv.safe_stop().confirmed
    script.assert_done()
    dead = Acl3000(TCP_RES, resource_manager=RefusingRM(), clock=FakeClock())
    report = dead.safe_stop()
    assert not report.confirmed and all("failed" in outcome for _, outcome in report.lines)
