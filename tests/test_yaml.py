"""YAML that cannot mean something else, and hostile YAML refused with one line, cheaply.

Work and memory are bounded by counting what the parser produced and by tracemalloc, never by
wall time."""
from __future__ import annotations

import math
import tracemalloc

import pytest
import yaml

from conftest import PROCEDURES, run_labkit
from labkit.core import yamlsrc
from labkit.core.errors import ConfigError
from labkit.procedure import schema as sch

# The task's bound for any refusal; the measured peaks are a few MB (see each test).
REFUSAL_PEAK_BYTES = 100e6


def value_of(text: str):
    return yamlsrc.load_yaml_text(f"v: {text}\n", "f.yaml").data["v"]


# ------------------------------------------------------------------------------ core schema

@pytest.mark.parametrize("text, want", [
    ("045", 45), ("0", 0), ("-7", -7), ("+1", 1), ("0o17", 15), ("0x1F", 31), ("0xff", 255),
    (".5", 0.5), ("-.5", -0.5), ("+.5", 0.5), ("1.", 1.0), ("1e3", 1000.0), ("5E-2", 0.05),
    ("1.5e+2", 150.0), (".inf", math.inf), ("-.Inf", -math.inf), ("+.INF", math.inf),
    ("true", True), ("False", False), ("on", True), ("OFF", False), ("yes", True), ("no", False),
    ("null", None), ("~", None), ("", None),
    # YAML 1.1 read these as 90, 5, 1000, octal 37 negated, a date: in 1.2 they are text
    ("1:30", "1:30"), ("0b101", "0b101"), ("1_000", "1_000"), ("-0x1F", "-0x1F"),
    ("2009-06-01", "2009-06-01"), ("y", "y"), ("n", "n"), ("0o8", "0o8"),
    ("'045'", "045"), ('"1e3"', "1e3"), ("!!int 045", 45), ("!!float 2", 2.0), ("!!str 12", "12"),
])
def test_scalars_follow_the_yaml_1_2_core_schema(text, want):
    got = value_of(text)
    assert got == want and type(got) is type(want)


def test_nan_is_a_float():
    assert math.isnan(value_of(".nan")) and math.isnan(value_of(".NaN"))


def test_keys_stay_names():
    got = yamlsrc.load_yaml_text("on: 1\noff: 2\nyes: 3\nnull: 4\n10597059: 5\n045: 6\n", "f").data
    assert got == {"on": 1, "off": 2, "yes": 3, "null": 4, 10597059: 5, 45: 6}


@pytest.mark.parametrize("text, line, message", [
    ("v: !!int 1:30\n", 1, "not a whole number"),
    ("a: 1\nv: !!float fast\n", 2, "not a number"),
    ("v: !!bool maybe\n", 1, "not a boolean"),
    ("v: !!python/object:os.system x\n", 1, "not supported"),
    ("v: !!binary aGVsbG8=\n", 1, "not supported"),
    ("a: 1\nv: !!set {a: null}\n", 2, "not supported"),
    ("a: 1\n---\nb: 2\n", 2, "more than one YAML document"),
])
def test_tags_and_documents_beyond_the_core_schema_are_refused(text, line, message):
    with pytest.raises(ConfigError) as e:
        yamlsrc.load_yaml_text(text, "f.yaml")
    assert message in e.value.message and e.value.line == line, str(e.value)
    assert str(e.value).startswith(f"f.yaml:{line}:")


def test_a_sexagesimal_duration_is_refused_for_a_number_field():
    text = "name: t\nsteps:\n  - servo: on\n  - wait: {duration_s: 1:30}\n"
    with pytest.raises(ConfigError) as e:
        sch.load_procedure_text(text, "p.yaml")
    assert (e.value.line, e.value.field) == (4, "steps[1].wait.duration_s")
    assert "expected a number" in e.value.message and "'1:30'" in e.value.message


def test_a_leading_zero_is_decimal_in_a_procedure():
    proc, _ = sch.load_procedure_text("name: t\nsteps:\n  - servo: on\n  - wait: {duration_s: 045}\n",
                                      "p.yaml")
    assert sch.step_params(proc.steps[1]).duration_s == 45


def test_both_parsers_read_the_same(monkeypatch):
    """libyaml when present, PyYAML's own parser otherwise: same data, same lines."""
    texts = [p.read_text() for p in sorted(PROCEDURES.glob("*.yaml"))]
    fast = [yamlsrc.load_yaml_text(t, "p") for t in texts]
    monkeypatch.setattr(yamlsrc, "_EventSource", yaml.SafeLoader)
    slow = [yamlsrc.load_yaml_text(t, "p") for t in texts]
    assert [(f.data, f.lines) for f in fast] == [(s.data, s.lines) for s in slow]


# ------------------------------------------------------------------------------ refusals

class CountingSource:
    """The event source, counting what it produced: a hard bound on the parser's work."""

    made = 0
    libyaml = True

    def __init__(self, text):
        fast = self.libyaml and yaml.__with_libyaml__
        self._src = yaml.CSafeLoader(text) if fast else yaml.SafeLoader(text)

    def get_event(self):
        CountingSource.made += 1
        return self._src.get_event()

    def __getattr__(self, name):
        return getattr(self._src, name)


def refuse_measured(monkeypatch, text: str, libyaml: bool = True):
    """(error, events the parser produced, tracemalloc peak bytes) of a refused text."""
    CountingSource.made = 0
    monkeypatch.setattr(CountingSource, "libyaml", libyaml)
    monkeypatch.setattr(yamlsrc, "_EventSource", CountingSource)
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as e:
            yamlsrc.load_yaml_text(text, "bad.yaml")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return e.value, CountingSource.made, peak


def billion_laughs() -> str:
    rows = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        prev, name = chr(96 + i), chr(97 + i)
        rows.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    return "\n".join(rows) + "\n"


def test_an_alias_bomb_is_refused_at_its_first_anchor(monkeypatch):
    err, events, peak = refuse_measured(monkeypatch, billion_laughs())
    assert (err.line, err.field) == (1, "a") and "anchors and aliases (&a)" in err.message
    # Refused at the third event after the stream start (document, mapping, key, the anchored
    # list): nothing was expanded, so nothing was allocated beyond the parser's first tokens.
    assert events <= 5 and peak < 1e6 < REFUSAL_PEAK_BYTES


@pytest.mark.parametrize("text, line, message", [
    ("base: {x: 1}\nuse: *b\n", 2, "(*b)"),
    ("base: &b {x: 1}\nuse:\n  <<: *b\n", 1, "(&b)"),
    ("steps:\n  - &s {wait: {duration_s: 1}}\n  - *s\n", 2, "(&s)"),
])
def test_anchors_and_aliases_are_refused(text, line, message):
    with pytest.raises(ConfigError) as e:
        yamlsrc.load_yaml_text(text, "bad.yaml")
    assert e.value.line == line and message in e.value.message


@pytest.mark.parametrize("parser", ["libyaml", "pyyaml"])
@pytest.mark.parametrize("form", ["flow", "flow-mapping", "block"])
def test_deep_nesting_is_refused_where_it_gets_too_deep(monkeypatch, form, parser):
    """Whichever refuses first, labkit's count of levels or the parser's own limit (libyaml's
    scanner reads up to 1024 characters of `[[[[` ahead of its first event), the refusal is
    labkit's one line at the line where the nesting is."""
    if parser == "libyaml" and not yaml.__with_libyaml__:
        pytest.skip("PyYAML built without libyaml")
    depth = 5000
    if form == "flow":
        text = "v: " + "[" * depth + "]" * depth + "\n"
    elif form == "flow-mapping":
        text = "v: " + "{a: " * depth + "1" + "}" * depth + "\n"
    else:
        text = "".join(" " * i + "k:\n" for i in range(depth))[:yamlsrc.MAX_BYTES]
    err, events, peak = refuse_measured(monkeypatch, text, libyaml=parser == "libyaml")
    assert err.message == "nested deeper than 32 levels", err.message
    assert str(err).startswith(f"bad.yaml:{err.line}: ")
    assert err.line == (yamlsrc.MAX_DEPTH + 1 if form == "block" else 1)
    # One event per level opened before the refusal, plus stream and document starts.
    assert events <= 2 * yamlsrc.MAX_DEPTH + 4
    assert peak < 2e6 < REFUSAL_PEAK_BYTES


def test_the_parsers_own_nesting_limit_is_said_in_labkits_words(monkeypatch):
    """libyaml as PyYAML 6.0.5 bundles it raises its own error past 1000 levels; an older one
    does not, so its exact exception is raised here to hold the wording on every version."""
    def limit_at(text):
        class Source(yaml.SafeLoader):
            def get_event(self):
                mark = yaml.error.Mark("<unicode string>", 1002, 0, 1002, None, None)
                raise yaml.scanner.ScannerError("while increasing flow level", mark,
                                                "exceeded maximum nesting depth", mark)
        return Source(text)

    monkeypatch.setattr(yamlsrc, "_EventSource", limit_at)
    with pytest.raises(ConfigError) as e:
        yamlsrc.load_yaml_text("v: " + "[" * 1001 + "]" * 1001 + "\n", "bad.yaml")
    assert str(e.value) == "bad.yaml:1: nested deeper than 32 levels"


def test_too_many_values_are_refused_at_the_cap(monkeypatch):
    text = "v: [" + "1, " * 300_000 + "1]\n"                # 0.9 MB: under the size cap
    assert len(text) < yamlsrc.MAX_BYTES
    err, events, peak = refuse_measured(monkeypatch, text)
    assert f"more than {yamlsrc.MAX_NODES} values" in err.message and err.line == 1
    assert events <= yamlsrc.MAX_NODES + 4
    # The text (0.9 MB as str) and one int, one path tuple and one dict entry per value
    # (~250 B each): ~14 MB measured; the bound is the requirement.
    assert peak < REFUSAL_PEAK_BYTES


def test_an_oversized_file_is_refused_without_reading_it(tmp_path):
    path = tmp_path / "huge.yaml"
    with open(path, "w") as f:                               # 200 000 steps: 2.4 MB
        f.write("name: huge\nsteps:\n")
        for _ in range(200_000):
            f.write("- servo: on\n")
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as e:
            sch.load_procedure(str(path))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert e.value.file == str(path) and "at most 1 MB" in e.value.message
    assert peak < 0.2e6          # the file's 2.4 MB were never read


def test_too_many_steps_under_the_caps_is_refused_by_the_schema():
    text = "name: t\nsteps:\n" + "  - servo: on\n" * 5000
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as e:
            sch.load_procedure_text(text, "p.yaml")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert e.value.field == "steps" and "1000" in e.value.message
    assert peak < REFUSAL_PEAK_BYTES


@pytest.mark.parametrize("case", ["laughs", "deep", "huge", "alias"])
def test_the_command_line_refuses_each_with_one_line(tmp_path, case):
    path = tmp_path / f"{case}.yaml"
    if case == "laughs":
        path.write_text(billion_laughs())
    elif case == "deep":
        path.write_text("name: t\nsteps: " + "[" * 5000 + "]" * 5000 + "\n")
    elif case == "huge":
        path.write_text("name: huge\nsteps:\n" + "- servo: on\n" * 200_000)
    else:
        path.write_text("name: t\nsteps:\n  - &s {servo: on}\n  - *s\n")
    r = run_labkit("check", path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"labkit check: error: {path}"), r.stderr
