"""Procedure files: YAML with line numbers, the pydantic schema and its JSON Schema export."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from labkit.core import yamlsrc
from labkit.core.errors import ConfigError
from labkit.procedure import schema as sch

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "procedures").glob("*.yaml"))
MARK = "#<-"


def marked_line(text: str) -> int:
    """1-based line of the marker comment: where the error must point."""
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if MARK in line]
    assert len(hits) == 1, "test text must mark exactly one line"
    return hits[0]


# ------------------------------------------------------------------------------ yamlsrc

def test_lines_of_keys_and_items():
    text = "a: 1\nb:\n  - x: 2\n    y: 3\n  - {z: 4}\nc: {d: [5, 6]}\n"
    got = yamlsrc.load_yaml_text(text, "f.yaml")
    assert got.data == {"a": 1, "b": [{"x": 2, "y": 3}, {"z": 4}], "c": {"d": [5, 6]}}
    assert got.lines[("a",)] == 1
    assert got.lines[("b", 0)] == 3 and got.lines[("b", 0, "y")] == 4
    assert got.lines[("b", 1, "z")] == 5
    assert got.lines[("c", "d", 1)] == 6
    assert got.line_of(("b", 1, "nonexistent", 3)) == 5   # deepest known prefix


def test_keys_stay_names_and_exponents_are_numbers():
    got = yamlsrc.load_yaml_text("on: off\nyes: 1e3\nn: 5E-2\ns: '1e3'\n", "f")
    assert got.data == {"on": False, "yes": 1000.0, "n": 0.05, "s": "1e3"}


@pytest.mark.parametrize("text, line, message", [
    ("a: 1\nb: [1, 2\nc: 3\n", 3, "syntax"),
    ("a: 1\n  b: 2\n", 2, "syntax"),
    ("a: 1\nb: 2\na: 3\n", 3, "given twice (first at line 1)"),
    ("a: {x: 1, x: 2}\n", 1, "given twice"),
    ("a: \"open\nb: 2\n", 3, "syntax"),
    ("a:\n\tb: 1\n", 2, "syntax"),
])
def test_yaml_errors_name_the_line(text, line, message):
    with pytest.raises(ConfigError) as e:
        yamlsrc.load_yaml_text(text, "bad.yaml")
    assert e.value.file == "bad.yaml" and e.value.line == line
    assert message in str(e.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError) as e:
        sch.load_procedure(str(tmp_path / "nope.yaml"))
    assert "nope.yaml" in str(e.value) and "cannot read" in str(e.value)


@pytest.mark.parametrize("text, message", [("", "empty"), ("# only a comment\n", "empty"),
                                           ("- a\n- b\n", "mapping"), ("just text\n", "mapping")])
def test_document_must_be_a_mapping(text, message):
    with pytest.raises(ConfigError, match=message):
        sch.load_procedure_text(text, "p.yaml")


# ------------------------------------------------------------------------------ the schema

GOOD = """\
name: good
description: a bit of everything
steps:
  - servo: on
  - servo: {state: off, axes: [inner]}
  - servo: {state: on, axes: all}
  - position: {outer_deg: 10, middle_deg: -5.5, inner_deg: 0}
  - position: {inner_deg: 1.5e1}
  - imu: {mode: polled, rate_hz: 20}
  - rate: {axis: outer, rate_dps: -6, accel_dps2: 50}
  - wait: {duration_s: 5, reason: let it settle}
  - warmup: {duration_s: 30}
  - record: {duration_s: 60, label: turn.1}
  - check: {packet_loss_max: 0.01, temperature_min_c: 10, temperature_max_c: 50}
  - check: {rate_steady: {axis: outer, tolerance_dps: 0.05}}
  - stop: all
  - stop: {axes: [outer, middle]}
  - servo: off
"""


def test_good_procedure_parses_to_normalised_params():
    proc, loaded = sch.load_procedure_text(GOOD, "good.yaml")
    kinds = [sch.step_kind(s) for s in proc.steps]
    assert kinds == ["servo", "servo", "servo", "position", "position", "imu", "rate", "wait",
                     "warmup", "record", "check", "check", "stop", "stop", "servo"]
    params = [sch.step_params(s) for s in proc.steps]
    assert params[0].state is True and params[0].axes == "all"
    assert params[1].state is False and params[1].axes == ["inner"]
    assert params[3].targets_deg() == {"outer": 10, "middle": -5.5, "inner": 0}
    assert params[4].targets_deg() == {"inner": 15.0}
    assert params[12].axes == "all" and params[13].axes == ["outer", "middle"]
    assert loaded.line_of(("steps", 9)) == 13


BASE = ["name: t", "steps:", "  - servo: on"]


def proc_text(*step_lines: str) -> str:
    return "\n".join(BASE + list(step_lines)) + "\n"


BAD_PROCEDURES = [
    # unknown step, with a suggestion
    (proc_text("  - recrod: {duration_s: 5, label: a}  #<-"), "steps[1]", "unknown step 'recrod'"),
    (proc_text("  - dance: {}  #<-"), "steps[1]", "unknown step"),
    # unknown keys, at the key's own line
    (proc_text("  - wait:", "      duraton_s: 5  #<-"), "steps[1].wait.duraton_s",
     "did you mean 'duration_s'"),
    (proc_text("  - record:", "      duration_s: 5", "      label: a", "      colour: red  #<-"),
     "steps[1].record.colour", "unknown key 'colour'"),
    ("name: t\nowner: me  #<-\nsteps:\n  - servo: on\n", "owner", "unknown key"),
    (proc_text("  - position: {outer: 0, middle: 0}  #<-"), "steps[1].position.outer",
     "did you mean 'outer_deg'"),
    # missing fields: at the line of the mapping that lacks them
    (proc_text("  - record:  #<-", "      label: a"), "steps[1].record.duration_s", "missing"),
    (proc_text("  - wait: {}  #<-"), "steps[1].wait.duration_s", "missing"),
    ("name: t  #<-\n", "steps", "missing"),
    ("steps:  #<-\n  - servo: on\n", "name", "missing"),
    (proc_text("  - imu: {mode: polled}  #<-"), "steps[1].imu", "needs rate_hz"),
    (proc_text("  - rate: {axis: outer}  #<-"), "steps[1].rate.rate_dps", "missing"),
    # wrong types
    (proc_text("  - wait: {duration_s: ten}  #<-"), "steps[1].wait.duration_s", "expected a number"),
    (proc_text("  - wait: {duration_s: '30'}  #<-"), "steps[1].wait.duration_s", "expected a number"),
    (proc_text("  - wait: {duration_s: true}  #<-"), "steps[1].wait.duration_s", "number"),
    (proc_text("  - servo: maybe  #<-"), "steps[1].servo", "on/off"),
    (proc_text("  - servo: {state: on, axes: [outr]}  #<-"), "steps[1].servo.axes[0]", "outer"),
    (proc_text("  - rate: {axis: yaw, rate_dps: 6}  #<-"), "steps[1].rate.axis", "'outer'"),
    (proc_text("  - imu: {mode: fast}  #<-"), "steps[1].imu.mode", "continuous"),
    (proc_text("  - stop: some  #<-"), "steps[1].stop", "'all'"),
    ("name: t\nsteps: servo  #<-\n", "steps", "list"),
    (proc_text("  - wait  #<-"), "steps[1]", "one-key mapping"),
    (proc_text("  - {wait: {duration_s: 1}, stop: all}  #<-"), "steps[1]", "one step per list item"),
    (proc_text("  - record: {duration_s: 5, label: 'two words'}  #<-"), "steps[1].record.label",
     "pattern"),
    ("name: 'my run'  #<-\nsteps:\n  - servo: on\n", "name", "pattern"),
    # numbers: finite and plausible
    (proc_text("  - wait: {duration_s: .nan}  #<-"), "steps[1].wait.duration_s", "finite"),
    (proc_text("  - position: {outer_deg: .inf}  #<-"), "steps[1].position.outer_deg", "finite"),
    (proc_text("  - rate: {axis: outer, rate_dps: -.inf}  #<-"), "steps[1].rate.rate_dps", "finite"),
    (proc_text("  - record: {duration_s: 1e9, label: a}  #<-"), "steps[1].record.duration_s",
     "86400"),
    (proc_text("  - warmup: {duration_s: 0}  #<-"), "steps[1].warmup.duration_s", "greater than 0"),
    (proc_text("  - wait: {duration_s: -3}  #<-"), "steps[1].wait.duration_s", "greater than 0"),
    (proc_text("  - position: {middle_deg: 720}  #<-"), "steps[1].position.middle_deg", "360"),
    (proc_text("  - check: {packet_loss_max: 2}  #<-"), "steps[1].check.packet_loss_max", "1"),
    # semantic checks inside one step
    (proc_text("  - position: {}  #<-"), "steps[1].position", "at least one"),
    (proc_text("  - check: {}  #<-"), "steps[1].check", "at least one"),
    (proc_text("  - check: {temperature_min_c: 50, temperature_max_c: 10}  #<-"), "steps[1].check",
     "below"),
    ("name: t\nsteps: []  #<-\n", "steps", "at least 1"),
    # syntax
    (proc_text("  - wait: {duration_s: 5", "  - servo: off  #<-"), "", "syntax"),
    (proc_text("  - wait: {duration_s: 5}", "  - wait: {duration_s: 5, duration_s: 6}  #<-"),
     "steps[2].wait.duration_s", "given twice"),
]


@pytest.mark.parametrize("text, field, message", BAD_PROCEDURES)
def test_bad_procedures_point_at_file_line_and_field(text, field, message):
    with pytest.raises(ConfigError) as e:
        sch.load_procedure_text(text, "bad.yaml")
    err = e.value
    assert (err.file, err.line, err.field) == ("bad.yaml", marked_line(text), field), str(err)
    assert message in err.message, str(err)
    assert str(err).startswith(f"bad.yaml:{marked_line(text)}:")


def test_load_procedure_from_file_names_the_file(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(proc_text("  - wait: {duration_s: .nan}"))
    with pytest.raises(ConfigError) as e:
        sch.load_procedure(str(path))
    assert e.value.file == str(path) and e.value.line == 4


# ------------------------------------------------------------------------------ numbers

@settings(max_examples=60, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True))
def test_durations_accepted_exactly_when_finite_and_plausible(x):
    text = proc_text(f"  - wait: {{duration_s: {_yaml_float(x)}}}")
    ok = math.isfinite(x) and 0 < x <= sch.MAX_DURATION_S
    if ok:
        proc, _ = sch.load_procedure_text(text, "p.yaml")
        assert sch.step_params(proc.steps[1]).duration_s == x
    else:
        with pytest.raises(ConfigError) as e:
            sch.load_procedure_text(text, "p.yaml")
        assert e.value.line == 4 and e.value.field == "steps[1].wait.duration_s"


def _yaml_float(x: float) -> str:
    if math.isnan(x):
        return ".nan"
    if math.isinf(x):
        return ".inf" if x > 0 else "-.inf"
    return repr(x)


# ------------------------------------------------------------------------------ JSON Schema

def _validator():
    import jsonschema

    schema = sch.json_schema()
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def test_shipped_procedures_exist():
    assert {p.stem for p in SHIPPED} >= {"static_20hz", "static_133hz", "yaw_rate_6dps"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_json_schema_accepts_shipped_procedures(path):
    data = yamlsrc.load_yaml(path).data
    errors = list(_validator().iter_errors(data))
    assert not errors, [e.message for e in errors]
    proc, _ = sch.load_procedure(str(path))          # and pydantic agrees
    assert proc.name == path.stem


@pytest.mark.parametrize("text", [
    proc_text("  - recrod: {duration_s: 5, label: a}"),
    proc_text("  - wait: {duraton_s: 5}"),
    proc_text("  - wait: {duration_s: ten}"),
    proc_text("  - imu: {mode: fast}"),
    proc_text("  - position: {outer: 0}"),
    proc_text("  - record: {duration_s: 1e9, label: a}"),
])
def test_json_schema_rejects_what_pydantic_rejects(text):
    data = yamlsrc.load_yaml_text(text, "p").data
    assert list(_validator().iter_errors(data))
    with pytest.raises(ConfigError):
        sch.load_procedure_text(text, "p")


def test_json_schema_accepts_every_step_form():
    data = yamlsrc.load_yaml_text(GOOD, "good.yaml").data
    assert not list(_validator().iter_errors(data))
