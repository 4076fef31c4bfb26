"""Station limits the controller is told and reads back: the pure builders and parser, and the
lines a plan's start sends through `Acl3000.send` then `read_limits` against literal bytes
(labkit.testing scripts)."""
import pytest

from labkit.core.axes import AxisLimits
from labkit.core.errors import AclError, TableError
from labkit.core.station import LimitForm
from labkit.core.station import ALL_LIMIT_MODES
from labkit.instruments.acl_commands import (MODES, PROFILER_MODES, limit_mode_lines, limit_program_lines,
                                             limit_readback_queries, mode_of_reply, parse_limit_readback)
from labkit.instruments.acutrol import Acl3000
from labkit.sim.acl_parser import parse_line
from labkit.testing import ProtocolScript, tcp_reply

STATION = {"outer": AxisLimits(number=1, max_rate_dps=100.0, max_accel_dps2=200.0),
           "middle": AxisLimits(number=2, max_rate_dps=60.0, max_accel_dps2=100.5,
                                position_min_deg=-90.0, position_max_deg=90.0)}
PRO = ["P", "R", "O"]
COMBINED = LimitForm(modes=PRO)
LEGACY_WORDS = LimitForm(style="legacy", mode_names="words", modes=PRO)
OK = b"\x00\x00\x00\x00\x02\x00\x00\x00OK"


def test_one_mode_table_names_every_profiler_mode_a_station_may_list():
    assert PROFILER_MODES == ALL_LIMIT_MODES                   # the station's letters, in order
    words = [m.word for m in MODES]
    replies = [r for m in MODES for r in m.replies]
    assert len(set(words)) == len(words) and len(set(replies)) == len(replies)
    # a mode goes out as its word and is read back from it: the same row both ways
    for m in MODES:
        if m.letter is not None:
            (line,) = limit_mode_lines(1, m.letter, 10.0, 20.0, LimitForm(mode_names="words"))
            assert line == f":Limit 1,{m.word},10,20"
        assert all(mode_of_reply(r.title()) == mode_of_reply(r) == m.word for r in m.replies)


def test_combined_letters_is_the_default_and_covers_every_profiler_mode():
    lines = limit_program_lines(STATION)
    assert lines[:6] == [f":Limit 1,{m},100,200" for m in "PRASTO"]
    assert lines[6:] == [f":Limit 2,{m},60,100.5" for m in "PRASTO"] + [
        ":Limit:HighPosition 2,90", ":Limit:LowPosition 2,-90"]
    assert limit_readback_queries(STATION) == [
        ":Limit? 1,P;Limit? 1,R;Limit? 1,A;Limit? 1,S;Limit? 1,T;Limit? 1,O",
        ":Limit? 2,P;Limit? 2,R;Limit? 2,A;Limit? 2,S;Limit? 2,T;Limit? 2,O;"
        ":Limit:HighPosition? 2;LowPosition? 2"]


def test_legacy_words_form():
    assert limit_program_lines({"outer": STATION["outer"]}, LEGACY_WORDS) == [
        ":Limit:Rate position,1,100", ":Limit:Acceleration position,1,200",
        ":Limit:Rate rate,1,100", ":Limit:Acceleration rate,1,200",
        ":Limit:Rate off,1,100", ":Limit:Acceleration off,1,200"]
    assert limit_readback_queries(STATION, LEGACY_WORDS)[1] == (
        ":Limit:Rate? position,2;Acceleration? position,2;Rate? rate,2;Acceleration? rate,2;"
        "Rate? off,2;Acceleration? off,2;HighPosition? 2;LowPosition? 2")


@pytest.mark.parametrize("form", [LimitForm(), LimitForm(mode_names="words"), LimitForm(style="legacy"),
                                  LimitForm(style="legacy", mode_names="words")])
def test_every_limit_line_parses_to_the_intended_units(form):
    expect = {"combined": "Limit", "legacy": None}[form.style]
    for line in limit_program_lines(STATION, form):
        (u,) = parse_line(line)
        assert u.key in ({expect} if expect else {"Limit:Rate", "Limit:Acceleration"}) | {
            "Limit:HighPosition", "Limit:LowPosition"}
    units = [u for q in limit_readback_queries(STATION, form) for u in parse_line(q)]
    assert all(u.query for u in units) and len(units) == 6 * (1 if expect else 2) * 2 + 2


def test_readback_is_compared_within_print_precision():
    rb = parse_limit_readback(STATION, ["100.000000,200.000000,10000;100.0000004,200,0;100,200.4,0",
                                        "60,100.5,0;60,100.5,0;60,100.5,0;90.0;-90"], COMBINED)
    # 100.0000004 (step 1e-7) is within 0.5e-7 + 5e-7 of 100; 200.4 (step 0.1) is 0.4 off 200
    assert rb.mismatches == ("outer axis (1) mode O acceleration: sent 200 deg/s^2, controller holds "
                             "200.4 deg/s^2",)
    assert rb.axes["middle"].position_max_deg == 90.0 and rb.axes["outer"].modes["O"].accel_dps2 == 200.4


def test_integer_print_tolerates_half_a_unit_only():
    rb = parse_limit_readback({"outer": STATION["outer"]}, ["100,200;100,200;100,201"], COMBINED)
    # printed as integers: half a unit (0.5) + 5e-7 separates 200 from 201
    assert len(rb.mismatches) == 1 and "mode O acceleration" in rb.mismatches[0]
    assert parse_limit_readback({"outer": STATION["outer"]}, ["100,200;100,200;100,200"], COMBINED).matches


@pytest.mark.parametrize("replies,match", [
    (["100,200;100,200"], "2 part"),                   # a query missing
    (["100,200;100,x;100,200"], "not a number"),
    (["100;100,200;100,200"], "rate,acceleration"),
    ([], "1 limit read-back replies expected"),
])
def test_malformed_readback_is_a_value_error(replies, match):
    with pytest.raises(ValueError, match=match):
        parse_limit_readback({"outer": STATION["outer"]}, replies, COMBINED)


def make(pairs, form, axes=STATION, framing="tcp"):
    script = ProtocolScript(pairs)
    drv = Acl3000("TCPIP0::127.0.0.1::9878::SOCKET" if framing == "tcp" else "GPIB0::1::INSTR",
                  framing=framing, axes=axes, limit_form=form, resource_manager=script.resource_manager())
    drv.open()
    return drv, script


def test_the_limit_lines_go_out_through_send_and_read_limits_reads_them_back():
    held = "100.000000,200.000000,10000.000000"
    mid = "60.000000,100.500000,10000.000000"
    drv, script = make([
        (b":Limit 1,P,100,200\n", OK), (b":Limit 1,R,100,200\n", OK), (b":Limit 1,O,100,200\n", OK),
        (b":Limit 2,P,60,100.5\n", OK), (b":Limit 2,R,60,100.5\n", OK), (b":Limit 2,O,60,100.5\n", OK),
        (b":Limit:HighPosition 2,90\n", OK), (b":Limit:LowPosition 2,-90\n", OK),
        (b":Limit? 1,P;Limit? 1,R;Limit? 1,O\n", tcp_reply(f"{held};{held};{held}")),
        (b":Limit? 2,P;Limit? 2,R;Limit? 2,O;:Limit:HighPosition? 2;LowPosition? 2\n",
         tcp_reply(f"{mid};{mid};{mid};90.000000;-90.000000")),
    ], COMBINED)
    drv.send(limit_program_lines(STATION, COMBINED))
    rb = drv.read_limits()
    script.assert_done()
    assert rb.matches and len(rb.queries) == 2
    assert rb.axes["middle"].modes["R"].accel_dps2 == 100.5
    assert (rb.axes["middle"].position_min_deg, rb.axes["outer"].position_max_deg) == (-90.0, None)


def test_read_limits_in_legacy_words_names_a_value_the_controller_did_not_take():
    one = {"outer": STATION["outer"]}
    drv, script = make([
        (b":Limit:Rate position,1,100\n", OK), (b":Limit:Acceleration position,1,200\n", OK),
        (b":Limit:Rate rate,1,100\n", OK), (b":Limit:Acceleration rate,1,200\n", OK),
        (b":Limit:Rate off,1,100\n", OK), (b":Limit:Acceleration off,1,200\n", OK),
        (b":Limit:Rate? position,1;Acceleration? position,1;Rate? rate,1;Acceleration? rate,1;"
         b"Rate? off,1;Acceleration? off,1\n", tcp_reply("100.0;200.0;500.0;200.0;100.0;200.0")),
    ], LEGACY_WORDS, axes=one)
    drv.send(limit_program_lines(one, LEGACY_WORDS))
    rb = drv.read_limits()
    script.assert_done()
    # the run refuses to move on it (tests/test_engine.py): here, what it names
    assert rb.mismatches == ("outer axis (1) mode R rate: sent 100 deg/s, controller holds 500 deg/s",)


def test_a_refused_limit_line_stops_the_lines_there():
    one = {"outer": STATION["outer"]}
    drv, script = make([(b":Limit 1,P,100,200\n", tcp_reply("outer axis: rate limit 100 outside", -222))],
                       COMBINED, axes=one)
    with pytest.raises(AclError, match=r":Limit 1,P,100,200.*-222"):
        drv.send(limit_program_lines(one, COMBINED))
    script.assert_done()


def test_read_limits_asks_for_the_station_axes_in_the_station_form():
    drv, script = make([(b":Limit? 1,P;Limit? 1,R;Limit? 1,O\n", tcp_reply("500,275,0;500,275,0;500,275,0")),
                        (b":Limit? 2,P;Limit? 2,R;Limit? 2,O;:Limit:HighPosition? 2;LowPosition? 2\n",
                         tcp_reply("60,100.5,0;60,100.5,0;60,100.5,0;1.0E+38;-1.0E+38"))], COMBINED)
    rb = drv.read_limits()
    script.assert_done()
    assert rb.axes["outer"].modes["P"].rate_dps == 500
    assert rb.axes["middle"].position_max_deg is None          # 1.0E+38: no limit held
    assert len(rb.mismatches) == 6 + 2                         # outer's rate and acc x3; middle's positions


def test_a_step_s_own_limit_is_held_to_its_value_not_the_station_s():
    """What a rate step with its own ramp checks: its (rate, acceleration) for the R mode."""
    one = {"outer": STATION["outer"]}
    reply = "100,200,0;100,1.5,0;100,200,0"
    drv, script = make([(b":Limit? 1,P;Limit? 1,R;Limit? 1,O\n", tcp_reply(reply))] * 2, COMBINED, axes=one)
    assert drv.read_limits({("outer", "R"): (100.0, 1.5)}).matches
    assert drv.read_limits().mismatches == (
        "outer axis (1) mode R acceleration: sent 200 deg/s^2, controller holds 1.5 deg/s^2",)
    script.assert_done()
    with pytest.raises(TableError, match=r"TCPIP0::.*limit read-back: 1 limit read-back replies expected"):
        drv.parse_limits(one, [])


def test_gpib_limit_lines_are_each_checked_against_the_error_queue():
    one = {"outer": STATION["outer"]}
    drv, script = make([(b":Limit 1,P,100,200\n", b""), (b":Query:Error?\n", b'0,"No error"\n'),
                        (b":Limit 1,R,100,200\n", b""), (b":Query:Error?\n", b'0,"No error"\n'),
                        (b":Limit 1,O,100,200\n", b""), (b":Query:Error?\n", b'0,"No error"\n'),
                        (b":Limit? 1,P;Limit? 1,R;Limit? 1,O\n", b"100,200,0;100,200,0;100,200,0\n")],
                       COMBINED, axes=one, framing="gpib")
    drv.send(limit_program_lines(one, COMBINED))
    assert drv.read_limits().matches
    script.assert_done()
