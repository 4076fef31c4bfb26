"""The plan that is checked is the plan that runs, for procedures nobody wrote by hand: hypothesis
builds small valid procedures (servo, position, rate, stop, wait, warm-up, record, within the
station's envelope), and for each the lines the table simulator received are exactly
`compile_plan(...).command_lines()`, in order.

Every example is a `labkit run` subprocess in virtual time (a few seconds each), so a handful of
examples, derandomized: the same procedures on every run of the suite.
"""
import textwrap

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import commands_only, run_labkit, session_of, sim_commands
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan

pytestmark = pytest.mark.timeout(900)
STATION = default_station()
AXES = ("outer", "middle", "inner")


def _num(lo, hi, digits=3):
    return st.floats(lo, hi, allow_nan=False).map(lambda v: round(v, digits))


@st.composite
def procedures(draw) -> str:
    """A procedure valid by construction: positions only with every axis at rest, records after
    the IMU step with every angle known, each axis stopped before the end."""
    steps = ["servo: on"]
    angles = ", ".join(f"{a}_deg: {draw(_num(-179, 179, 2))}" for a in AXES)
    steps.append(f"position: {{{angles}}}")
    mode = draw(st.sampled_from(["continuous", "polled"]))
    steps.append("imu: {mode: continuous}" if mode == "continuous"
                 else f"imu: {{mode: polled, rate_hz: {draw(st.sampled_from([5, 10, 20]))}}}")
    steps.append(f"warmup: {{duration_s: {draw(_num(0.2, 1.5, 1))}}}")
    turning: set = set()
    n_records = 0
    for _ in range(draw(st.integers(2, 4))):
        kind = draw(st.sampled_from(["record", "rate", "wait", "stop", "position"]))
        if kind == "position" and turning:
            kind = "stop"
        if kind == "record":
            n_records += 1
            steps.append(f"record: {{duration_s: {draw(_num(0.5, 2.0, 1))}, label: r{n_records}}}")
        elif kind == "rate":
            axis = draw(st.sampled_from(AXES))
            lim = STATION.axis(axis)
            rate = draw(_num(0.5, 30.0, 2)) * draw(st.sampled_from([1, -1]))
            accel = draw(st.one_of(st.none(), _num(5.0, lim.max_accel_dps2, 1)))
            steps.append(f"rate: {{axis: {axis}, rate_dps: {rate}"
                         + ("" if accel is None else f", accel_dps2: {accel}") + "}")
            turning.add(axis)
        elif kind == "wait":
            steps.append(f"wait: {{duration_s: {draw(_num(0.1, 1.0, 2))}}}")
        elif kind == "stop":
            steps.append("stop: all")
            turning.clear()
        else:
            axis = draw(st.sampled_from(AXES))
            steps.append(f"position: {{{axis}_deg: {draw(_num(-179, 179, 2))}}}")
    if turning:
        steps.append("stop: all")
    steps.append("servo: off")
    return "name: generated\nsteps:\n" + textwrap.indent("\n".join(f"- {s}" for s in steps), "  ") \
        + "\n"


@settings(max_examples=5, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(text=procedures())
def test_a_generated_procedure_sends_exactly_its_plan(tmp_path_factory, text):
    work = tmp_path_factory.mktemp("generated")
    path = work / "generated.yaml"
    path.write_text(text)
    plan = compile_plan(str(path), STATION)        # valid by construction: this must not raise
    p = run_labkit("run", path, "--out", work / "out", "--seed", "5", "--no-calibrate",
                   "--quiet", timeout=300)
    assert p.returncode == 0, f"{text}\n{p.stdout}\n{p.stderr[-2000:]}"
    assert commands_only(sim_commands(session_of(p))) == plan.command_lines(), text
