"""The ACL3000 driver at the protocol level: the literal bytes it writes and the canned replies it
reads, in both framings, through labkit.testing's scripted pyvisa resource manager (the edge
labkit does not own). A TCP reply is `tcp_reply(text, code)` (two 32-bit words then the text);
a GPIB command gets no reply and is followed by the error-queue query. The driver's commands are
the plan's lines through `send` (formed by acl_commands, the functions the plan compiler calls);
what a plan may not ask for is the compiler's to refuse (tests/test_plan.py)."""
import threading

import pytest

from labkit.core.axes import full_envelope
from labkit.core.errors import AclError, TableError, TableFault
from labkit.core.station import LimitForm
from labkit.instruments import acl_commands as acl
from labkit.instruments.acutrol import Acl3000
from labkit.instruments.protocols import AxisState, Cancelled, TableState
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
@pytest.mark.parametrize("lines,expected", [
    (acl.commands_start([1, 2, 3]), [b"*CLS\n", b":Util:Lock ON\n", b":Util:Form Float\n",
                                     b":Int:Reset\n", b":Mode:Off 1;Off 2;Off 3\n"]),
    (acl.commands_servo([1, 3], True), [b":Mode:Off 1;Off 3\n", b":Int:Close 1;Close 3\n"]),
    (acl.commands_servo([2], False), [b":Mode:Off 2\n", b":Int:Open 2\n"]),
    (acl.commands_move_to({1: 10.5, 3: -3.0}), [b":Dem:Pos 1,10.5;Pos 3,-3;:Mode:Pos 1;Pos 3\n"]),
    (acl.commands_rate(1, 6.0), [b":Dem:Rate 1,6;:Mode:Rate 1\n"]),
    (acl.commands_rate(1, -0.0001234), [b":Dem:Rate 1,-0.000123;:Mode:Rate 1\n"]),
    (acl.commands_stop([1, 2, 3]), [b":Mode:Off 1;Off 2;Off 3\n"]),
    (acl.commands_stop([2]), [b":Mode:Off 2\n"]),
    (acl.limit_mode_lines(1, "R", 100.0, 1.5), [b":Limit 1,R,100,1.5\n"]),
    (acl.limit_mode_lines(3, "R", 200.0, 0.25, LimitForm(style="legacy", mode_names="words")),
     [b":Limit:Rate rate,3,200\n", b":Limit:Acceleration rate,3,0.25\n"]),
])
def test_send_writes_the_plan_s_lines_in_order(framing, lines, expected):
    drv, script = make(framing, cmds(framing, *expected))
    assert drv.send(lines) is None
    script.assert_done()


@FRAMINGS
def test_a_refused_line_stops_the_lines_after_it(framing):
    drv, script = make(framing, cmd(framing, b":Mode:Off 1;Off 3\n")
                       + cmd(framing, b":Int:Close 1;Close 3\n", -300, "outer axis fault latched"))
    with pytest.raises(AclError, match="fault latched"):
        drv.send(acl.commands_servo([1, 3], True) + acl.commands_rate(1, 6.0))
    script.assert_done()                     # the rate line never went


@FRAMINGS
def test_queries_read_canned_replies(framing):
    a = lambda line, reply: ask(framing, line, reply)   # noqa: E731
    drv, script = make(framing, [
        *a(b"*IDN?\n", "ACUTRONIC,ACL3000,1234,5.6"),
        *a(b":Query:System?\n", "3,1,2,3"),
        *a(b":Stat:CSR? A2DYN,8\n", "1"),
        *a(b":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3\n", "1;2;3;4;5;6"),   # one round trip
        *a(b":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3;:Int? 1;Int? 2;Int? 3\n",
           "10.0001;44.1250;0.0001;6.000000;0.000000;-1.500000;Close;Open;Fault"),
        *a(b":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3;:Int? 1;Int? 2;Int? 3;"
           b":Mode? 1;Mode? 2;Mode? 3\n", "1;2;3;4;5;6;C;O;F;R;Off;A"),
    ])
    assert drv.identify() == "ACUTRONIC,ACL3000,1234,5.6"
    assert drv.query_axes() == [1, 2, 3]
    assert drv.query(":Stat:CSR? A2DYN,8") == "1"
    state = drv.read()
    assert isinstance(state, TableState)
    assert state.position_deg == {"outer": 1, "middle": 2, "inner": 3}
    assert state.rate_dps == {"outer": 4, "middle": 5, "inner": 6}
    state, locks = drv.read_with_interlocks()
    assert state.position_deg == {"outer": 10.0001, "middle": 44.125, "inner": 0.0001}
    assert state.rate_dps == {"outer": 6.0, "middle": 0.0, "inner": -1.5}
    assert locks == {"outer": "close", "middle": "open", "inner": "fault"}
    state, locks, modes = drv.read_full()
    assert state.rate_dps == {"outer": 4, "middle": 5, "inner": 6}
    assert locks == {"outer": "close", "middle": "open", "inner": "fault"}
    assert modes == {"outer": "rate", "middle": "off", "inner": "abort"}
    script.assert_done()


@FRAMINGS
@pytest.mark.parametrize("reply,states", [
    ("Position;Rate;Synthesis;Close;Close;Closed", [("position", "close"), ("rate", "close"),
                                                   ("synthesis", "close")]),
    ("P;R;S;C;C;C", [("position", "close"), ("rate", "close"), ("synthesis", "close")]),
    ("Off;ABORT;t;Open;fault;o", [("off", "open"), ("abort", "fault"), ("tracking", "open")]),
    ("ARate;Homing;O;Open;Stuck;O", [("arate", "open"), ("homing", "stuck"), ("off", "open")]),
])
def test_axis_states_read_modes_and_interlocks_as_words_or_letters(framing, reply, states):
    drv, script = make(framing, ask(framing, b":Mode? 1;Mode? 2;Mode? 3;:Int? 1;Int? 2;Int? 3\n",
                                    reply))
    assert drv.axis_states() == {a: AxisState(*s) for a, s in zip(("outer", "middle", "inner"), states)}
    script.assert_done()


@FRAMINGS
def test_check_axes_asks_and_names_a_missing_axis(framing):
    drv, script = make(framing, ask(framing, b":Query:System?\n", "3,1,2,3"))
    drv.check_axes()
    script.assert_done()
    drv2, script2 = make(framing, ask(framing, b":Query:System?\n", "2,1,2"))
    with pytest.raises(TableError, match=r"missing inner \(axis 3\)"):
        drv2.check_axes()
    script2.assert_done()                    # asked, nothing commanded


POLL_13 = (b":Int? 1;Int? 3;:Mode? 1;Mode? 3;:Dem:Pos? 1;Pos? 3;:Read:Pos? 1;Pos? 3;Rate? 1;Rate? 3;"
           b":Stat:CSR? A1DYN,8;CSR? A3DYN,8\n")
POLL_2 = b":Int? 2;:Mode? 2;:Dem:Pos? 2;:Read:Pos? 2;Rate? 2;:Stat:CSR? A2DYN,8\n"


@FRAMINGS
def test_wait_in_position_polls_one_line_and_sleeps_on_the_clock(framing):
    drv, script = make(framing, [
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;9.5;-10.2;3;-4;0;0"),
        # bit unset on 1
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;10;-10.0004;0;0.002;0;1"),
        # continuous axis: 350 and -10 are the same place
        *ask(framing, POLL_13, "Close;Close;Position;Position;10;350;10.0002;-9.9996;0.001;-0.002;1;1"),
    ], poll_s=0.25)
    drv.wait_in_position(["outer", "inner"])
    script.assert_done()
    assert drv.clock.sleeps == [0.25, 0.25]


@FRAMINGS
def test_wait_in_position_times_out_in_clock_seconds(framing):
    drv, script = make(framing, ask(framing, POLL_2, "Close;Position;5;1;2;0") * 7, poll_s=0.5)
    with pytest.raises(TableError, match="not in position after 3"):
        drv.wait_in_position(["middle"], timeout_s=3.0)
    script.assert_done()                     # polls at 0, 0.5, ..., 3.0 clock seconds
    assert drv.clock.t == pytest.approx(3.0)


@FRAMINGS
@pytest.mark.parametrize("reply,error,match", [
    ("Fault;Abort;5;1;0;1", TableFault, "middle axis interlock went to Fault"),
    ("Open;Off;5;5;0;1", TableError, "middle axis interlock is open"),
    ("Close;Rate;5;1;6;0", TableError, "middle axis is in rate mode"),
    ("Close;Position;5;1;x;0", TableError, "unexpected reply"),
])
def test_wait_in_position_refuses_what_is_not_a_held_position(framing, reply, error, match):
    drv, script = make(framing, ask(framing, POLL_2, reply))
    with pytest.raises(error, match=match):
        drv.wait_in_position(["middle"])
    script.assert_done()


@FRAMINGS
def test_wait_rate_steady_needs_the_rate_held_for_settle_time(framing):
    rates = [0.5, 5.0, 5.995, 6.004, 6.1, 6.0, 6.0, 6.0, 6.0, 6.0]
    # within 0.01 from poll 3, broken at poll 5 (6.1), steady from poll 6 to poll 10 (1 s later)
    drv, script = make(framing, [x for r in rates
                                 for x in ask(framing, b":Int? 1;:Read:Rate? 1\n", f"Close;{r}")],
                       poll_s=0.25)
    drv.wait_rate_steady("outer", 6.0, settle_s=1.0)
    script.assert_done()
    drv2, _ = make(framing, ask(framing, b":Int? 1;:Read:Rate? 1\n", "Close;3.0") * 6, poll_s=1.0)
    with pytest.raises(TableError, match="not steady"):
        drv2.wait_rate_steady("outer", 6.0, timeout_s=5.0)
    drv3, _ = make(framing, ask(framing, b":Int? 1;:Read:Rate? 1\n", "Open;3.0"))
    with pytest.raises(TableError, match="open"):
        drv3.wait_rate_steady("outer", 6.0)


READ = b":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3\n"


@FRAMINGS
def test_wait_at_rest_reads_until_the_named_axes_are_still(framing):
    # the outer axis brakes; the inner one turns on and is not waited for
    drv, script = make(framing, [*ask(framing, READ, "0;0;0;2.5;0;10"),
                                 *ask(framing, READ, "0;0;0;0.02;0;10"),
                                 *ask(framing, READ, "0;0;0;0.004;0;10")], poll_s=0.5)
    drv.wait_at_rest(["outer", "middle"])
    script.assert_done()
    assert drv.clock.sleeps == [0.5, 0.5]
    drv2, script2 = make(framing, ask(framing, READ, "0;0;0;1;0;0") * 3, poll_s=1.0)
    with pytest.raises(TableFault, match="not at rest after 2.00 s: outer at 1.0000 deg/s"):
        drv2.wait_at_rest(["outer"], timeout_s=2.0)
    script2.assert_done()


@FRAMINGS
def test_a_wait_ends_at_once_when_cancelled(framing):
    cancel = threading.Event()
    cancel.set()
    drv, script = make(framing, ask(framing, READ, "0;0;0;1;0;0"))
    with pytest.raises(Cancelled):
        drv.wait_at_rest(["outer"], cancel=cancel)
    script.assert_done()
    assert drv.clock.t == 0.0


def test_tcp_error_reply_raises_acl_error_with_the_controller_text():
    drv, script = make("tcp", [(b":Dem:Rate 1,6;:Mode:Rate 1\n",
                                b"\x23\xff\xff\xff\x2c\x00\x00\x00"
                                b"outer axis interlock is open: close it first")])
    with pytest.raises(AclError) as e:
        drv.send(acl.commands_rate(1, 6.0))
    assert e.value.code == -221 and e.value.text == "outer axis interlock is open: close it first"
    assert e.value.command == ":Dem:Rate 1,6;:Mode:Rate 1" and e.value.resource == drv.resource


def test_tcp_error_without_text_asks_the_controller_for_it():
    drv, script = make("tcp", [(b":Int:Reset\n", tcp_reply("", -300)),
                               (b":Query:Error? -300\n", tcp_reply('"Device-specific error"'))])
    with pytest.raises(AclError) as e:
        drv.send([":Int:Reset"])
    assert e.value.text == "Device-specific error"
    script.assert_done()


def test_gpib_error_comes_from_the_error_queue():
    drv, script = make("gpib", [(b":Mode:Off 1\n", b""), (ERR_Q, NO_ERROR),
                                (b":Int:Close 1\n", b""), (ERR_Q, b'-300,"outer axis fault latched"\n')])
    with pytest.raises(AclError) as e:
        drv.send(acl.commands_servo([1], True))
    assert e.value.code == -300 and e.value.text == "outer axis fault latched"
    script.assert_done()


def test_gpib_refused_query_times_out_and_names_the_queued_error():
    drv, script = make("gpib", [(b":Int? 1\n", b""), (ERR_Q, b'-224,"axis 1 is not present"\n')])
    with pytest.raises(AclError, match="not present"):
        drv.query(":Int? 1")
    script.assert_done()


# --- TCP framing variants: the reader takes any of them without configuration -----------------

SYSTEM = b":Query:System?\n"


@pytest.mark.parametrize("first,second", [
    # (reply to :Query:System?, reply to *IDN?) as the controller might frame them
    (b"\x00\x00\x00\x00\x07\x00\x00\x003,1,2,3", b"\x00\x00\x00\x00\x03\x00\x00\x00A,B"),         # bare text
    # NUL counted
    (b"\x00\x00\x00\x00\x08\x00\x00\x003,1,2,3\x00", b"\x00\x00\x00\x00\x04\x00\x00\x00A,B\x00"),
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
    drv, script = make("tcp", [(SYSTEM, tcp_reply("3,1,2,3") + b"\x00"),
                               (b"*IDN?\n", tcp_reply("A,B") + b"Z")])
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
    drv.send([":Util:Lock ON"])
    assert drv.identify() == "A,B"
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
