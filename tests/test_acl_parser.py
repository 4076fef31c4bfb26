"""ACL parsing as the controller does it: abbreviations, case, chaining, root colon, errors."""
import pytest

from labkit.sim.acl_parser import AclParseError, parse_line


def one(line):
    (u,) = parse_line(line)
    return u.path, u.query, u.args


@pytest.mark.parametrize("line", [":Demand:Position 3,10.5", ":Dem:Pos 3,10.5", ":D:P 3,10.5",
                                  ":demand:position 3,10.5", ":DEM:POS 3,10.5", "Dem:Pos 3,10.5",
                                  "  :dEm:pOsItIoN   3 , 10.5  "])
def test_abbreviations_case_and_optional_first_colon(line):
    assert one(line) == (("Demand", "Position"), False, (3, 10.5))


def test_query_forms_and_commons():
    assert one(":R:P? 2") == (("Read", "Position"), True, (2,))
    assert one(":Mode? 1") == (("Mode",), True, (1,))
    assert one(":Int? 3") == (("Interlock",), True, (3,))
    assert one("*idn?") == (("*IDN",), True, ())
    assert one("*CLS") == (("*CLS",), False, ())
    assert one(":Stat:CSR? a1dyn,8") == (("Status", "CSR"), True, ("A1DYN", 8))
    assert one(":Limit 1,p,100,200") == (("Limit",), False, (1, "P", 100.0, 200.0))
    assert one(":Limit:Abs? 2") == (("Limit", "Absolute"), True, (2,))
    assert one(":Q:Sys?") == (("Query", "System"), True, ())
    assert one(":U:L on") == (("Utility", "Lockout"), False, (True,))
    assert one(":Int:Reset") == (("Interlock", "Reset"), False, ())


def test_chaining_stays_in_the_subsystem():
    units = parse_line(":Mode:Position 1;Rate 2;off 3")
    assert [(u.path, u.args) for u in units] == [(("Mode", "Position"), (1,)), (("Mode", "Rate"), (2,)),
                                                 (("Mode", "Off"), (3,))]
    reads = parse_line(":R:P? 1;P? 2;P? 3")
    assert [u.args[0] for u in reads] == [1, 2, 3] and all(u.path == ("Read", "Position") for u in reads)


def test_leading_colon_returns_to_the_root():
    units = parse_line(":Dem:Pos 2,0.01;:Mode:Pos 2")
    assert [u.path for u in units] == [("Demand", "Position"), ("Mode", "Position")]
    with pytest.raises(AclParseError) as e:        # relative: Mode is not under Demand
        parse_line(":Dem:Pos 2,0.01;Mode:Pos 2")
    assert e.value.code == -113
    # a root-level leaf keeps the root as the current path
    assert [u.path for u in parse_line(":Int? 1;Int? 2;Mode? 1")] == [("Interlock",)] * 2 + [("Mode",)]


@pytest.mark.parametrize("line,code", [
    (":D:P,3,10.5", -102),          # comma before the arguments
    (":Demand:Postion 3,10.5", -113),  # misspelt
    (":Dmd:Pos 3,1", -113),
    (":L:A 1,P,1", -110),           # Limit:Acceleration or Limit:Absolute
    (":Read:Pos 1", -113),          # query-only
    (":Int:Close? 1", -113),        # command-only
    (":R:P? ALL", -104),            # ALL is for commands only
    (":D:P 3", -109),
    (":D:P 3,1,2", -108),
    (":D:P 3,abc", -104),
    (":D:P 3,nan", -104),
    (":D:P 3,,1", -102),
    (":D::P 3,1", -102),
    ("*FOO?", -113),
    (":Limit 1,X,1,1", -141),       # not a profiler mode (letter or word)
])
def test_parse_errors(line, code):
    with pytest.raises(AclParseError) as e:
        parse_line(line)
    assert e.value.code == code and e.value.text


def test_all_is_accepted_by_commands():
    assert one(":Mode:Off ALL") == (("Mode", "Off"), False, ("ALL",))
    assert one(":Int:Close all") == (("Interlock", "Close"), False, ("ALL",))


def test_an_error_anywhere_rejects_the_whole_line():
    with pytest.raises(AclParseError):
        parse_line(":Mode:Off 1;Off 2;Of 3;Bogus 4")


def test_every_line_a_plan_is_built_of_parses_to_the_intended_commands():
    from labkit.instruments import acl_commands as c
    plan = (c.commands_start([1, 2, 3]) + c.commands_servo([1, 3], True) + c.commands_servo([2], False)
            + c.commands_move_to({1: 10.0, 2: -5.5}) + c.commands_rate(1, -6.0)
            + c.limit_mode_lines(1, "R", 100.0, 5.0) + c.commands_stop([1, 2, 3])
            + c.commands_safe_stop([1, 2, 3]))
    keys = [u.key for line in plan for u in parse_line(line)]
    assert keys == [
        "*CLS", "Utility:Lockout", "Utility:Format", "Interlock:Reset", *["Mode:Off"] * 3,
        "Mode:Off", "Mode:Off", "Interlock:Close", "Interlock:Close", "Mode:Off", "Interlock:Open",
        "Demand:Position", "Demand:Position", "Mode:Position", "Mode:Position",
        "Demand:Rate", "Mode:Rate", "Limit", *["Mode:Off"] * 3,
        *["Mode:Off"] * 3, *["Interlock:Open"] * 3, "Utility:Lockout"]
    assert parse_line(c.commands_move_to({3: 1e-6})[0])[0].args == (3, 1e-6)


# --- the forms the real controller takes: the manual's and those public drivers send ----------

@pytest.mark.parametrize("line,key,args", [
    # combined limits: <axis|ALL>,<mode>,<rate>,<acc>[,<jerk>], mode as a letter or a word
    (":Limit 1,P,100,200", "Limit", (1, "P", 100.0, 200.0)),
    (":Limit ALL,rate,100,200,1000", "Limit", ("ALL", "R", 100.0, 200.0, 1000.0)),
    (":limit 2,pos,1,2", "Limit", (2, "P", 1.0, 2.0)),
    (":LIMIT 3,Absolute Rate,1,2", "Limit", (3, "A", 1.0, 2.0)),
    (":lim 1,absolute   r,1,2", "Limit", (1, "A", 1.0, 2.0)),
    (":lim 1,arate,1,2", "Limit", (1, "A", 1.0, 2.0)),
    (":lim 1,a,1,2", "Limit", (1, "A", 1.0, 2.0)),            # a letter wins over the prefixes
    (":lim 1,synth,1,2", "Limit", (1, "S", 1.0, 2.0)),
    (":lim 1,track,1,2", "Limit", (1, "T", 1.0, 2.0)),
    (":lim 1,OFF,1,2", "Limit", (1, "O", 1.0, 2.0)),
    (":limit? 2,position", "Limit?", (2, "P")),
    (":Limit? 1,o", "Limit?", (1, "O")),
    # legacy limits: <mode>,<axis>,<value>
    (":Limit:Rate P,1,100", "Limit:Rate", ("P", 1, 100.0)),
    (":lim:rate pos,1,100", "Limit:Rate", ("P", 1, 100.0)),
    (":lim:acc rate,1,20", "Limit:Acceleration", ("R", 1, 20.0)),
    (":Limit:Acceleration Off,ALL,5", "Limit:Acceleration", ("O", "ALL", 5.0)),
    (":limit:acc? rate,1", "Limit:Acceleration?", ("R", 1)),
    (":Limit:Rate? synthesis,3", "Limit:Rate?", ("S", 3)),
    (":Limit:HighPosition 2,90", "Limit:HighPosition", (2, 90.0)),
    (":lim:high? 2", "Limit:HighPosition?", (2,)),
    (":limit:lowposition 2,-90", "Limit:LowPosition", (2, -90.0)),
    (":lim:low? 2", "Limit:LowPosition?", (2,)),
    (":lim:vtrip 1,550", "Limit:Vtrip", (1, 550.0)),
    (":lim:vtrip? 1", "Limit:Vtrip?", (1,)),
    (":limit:absolute? 1", "Limit:Absolute?", (1,)),
    (":lim:abs? 1", "Limit:Absolute?", (1,)),
    # modes: the leaf form and the mode as an argument
    (":Mode:Off 1", "Mode:Off", (1,)),
    (":mode:pos 1", "Mode:Position", (1,)),
    (":mode:rate all", "Mode:Rate", ("ALL",)),
    (":mode:synth 2", "Mode:Synthesis", (2,)),
    (":mode:abort 3", "Mode:Abort", (3,)),
    (":mode 1,rate", "Mode", (1, "rate")),
    (":mode 1,pos", "Mode", (1, "position")),
    (":MODE ALL,Off", "Mode", ("ALL", "off")),
    (":mode 2,SYNTH", "Mode", (2, "synthesis")),
    (":mode 3,abo", "Mode", (3, "abort")),
    (":mode 3,abs", "Mode", (3, "arate")),
    (":mode? 1", "Mode?", (1,)),
    # the rest of what public drivers send
    (":dem:delta 1,30", "Demand:DeltaPosition", (1, 30.0)),
    ("*stb?", "*STB?", ()),
    (":interlock? 1", "Interlock?", (1,)),
])
def test_controller_forms(line, key, args):
    (u,) = parse_line(line)
    assert (u.key, u.args) == (key, args)


@pytest.mark.parametrize("line,code,text", [
    (":mode 1,a", -141, "ambiguous: abort, arate, absolute rate"),
    (":mode 1,ab", -141, "ambiguous: abort, absolute rate"),
    (":Limit 1,Q,1,2", -141, "not a profiler mode"),
    (":lim:rate 1,pos,100", -104, "not a valid profiler mode"),     # axis first is the other form
    (":Limit 1,1,1,2", -104, "not a valid profiler mode"),
    (":mode 1,tracking", -141, "not a servo mode"),
    (":mode 1", -109, "needs 2"),
    (":mode 1,rate,3", -108, "at most 2"),
    (":Limit? ALL,P", -104, "ALL is accepted by commands"),
])
def test_mode_argument_errors(line, code, text):
    with pytest.raises(AclParseError) as e:
        parse_line(line)
    assert e.value.code == code and text in e.value.text
