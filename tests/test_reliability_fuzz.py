"""Fuzzed bad input to `labkit run`: procedures and station files with wrong types, unknown steps,
rates, positions and accelerations beyond the envelope, missing fields, YAML syntax errors, huge
numbers and NaN. Each is refused with one line naming the file, the line and the field, without
a traceback, and the simulators, reached by address as real instruments are, receive nothing.

The strategies live in validation/campaign/fuzz.py; validation/fault_campaign.py runs 1000 of
them, here fewer.
"""
import sys
import textwrap

import pytest
from hypothesis import HealthCheck, given, settings

from conftest import ROOT, commands_since, run_labkit

sys.path.insert(0, str(ROOT / "validation"))
from campaign import fuzz as fc  # noqa: E402

from labkit.sim.serve import SimConfig, start_in_process  # noqa: E402

pytestmark = pytest.mark.timeout(600)
STRATEGIES = fc.strategies()
FUZZ = settings(deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def bench():
    with start_in_process(SimConfig(speed=1.0, seed=5)) as h:
        yield h


def _assert_rejected(case, bench, work):
    r = fc.check_rejected(case, bench, work)
    assert r["rejected"], (f"{case.kind}: {r['why']}\nmessage: {r['message']}\n"
                           f"--- procedure\n{case.procedure}--- station\n{case.station}")


@settings(FUZZ, max_examples=150)
@given(case=STRATEGIES["procedure"])
def test_fuzzed_bad_procedures_are_refused_before_any_byte(bench, tmp_path, case):
    _assert_rejected(case, bench, tmp_path)


@settings(FUZZ, max_examples=80)
@given(case=STRATEGIES["station"])
def test_fuzzed_bad_station_files_are_refused_before_any_byte(bench, tmp_path, case):
    _assert_rejected(case, bench, tmp_path)


@settings(FUZZ, max_examples=60)
@given(case=STRATEGIES["beyond_station"])
def test_a_procedure_cannot_exceed_the_station_envelope(bench, tmp_path, case):
    _assert_rejected(case, bench, tmp_path)


def test_the_check_itself_fails_on_a_wrong_expectation(bench, tmp_path):
    """A rejection aimed at another line or field, or a good input, does not pass."""
    bad = fc.BadInput("x", "name: fz\nsteps:\n  - servo: on\n  - spin: 3\n", line=4,
                      field="steps[1]: unknown step")
    assert fc.check_rejected(bad, bench, tmp_path)["rejected"]
    for wrong in (fc.BadInput("x", bad.procedure, line=3, field=bad.field),
                  fc.BadInput("x", bad.procedure, line=4, field="steps[2]")):
        assert not fc.check_rejected(wrong, bench, tmp_path)["rejected"]


def test_empty_procedure_file_is_named_without_a_line(bench, tmp_path):
    case = fc.BadInput("empty", "", line=None, field="the file is empty")
    _assert_rejected(case, bench, tmp_path)


# A few through a fresh interpreter, exactly as a user runs them.
SUBPROCESS_CASES = {
    "nan_rate": ("steps:\n  - servo: on\n  - rate: {axis: inner, rate_dps: .nan}\n", None, 3,
                 "steps[1].rate.rate_dps"),
    "huge_position": ("steps:\n  - servo: on\n  - position: {middle_deg: 1e308}\n", None, 3,
                      "steps[1].position.middle_deg"),
    "station_accel_string": (
        "steps:\n  - servo: on\n",
        "table:\n  axes:\n    inner: {number: 3, max_rate_dps: 10, max_accel_dps2: lots}\n", 3,
        "table.axes.inner.max_accel_dps2"),
}


@pytest.mark.parametrize("name", sorted(SUBPROCESS_CASES))
def test_bad_input_through_the_command_line(tmp_path, bench, name):
    steps, station, line, field = SUBPROCESS_CASES[name]
    proc = tmp_path / "p.yaml"
    proc.write_text("name: fz\n" + steps)
    argv = ["run", proc, "--imu", bench.imu_port, "--table", bench.table_resource, "--out", tmp_path]
    target = proc
    if station:
        target = tmp_path / "station.yaml"
        target.write_text(textwrap.dedent(station))
        argv += ["--station", target]
    else:
        line += 1                                      # the name line
    n_cmd, n_imu = len(bench.table_sim.command_log), bench.imu_sim.bytes_received
    r = run_labkit(*argv, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and f"{target}:{line}: {field}:" in err, err
    assert commands_since(bench.table_sim, n_cmd) == [] and bench.imu_sim.bytes_received == n_imu
