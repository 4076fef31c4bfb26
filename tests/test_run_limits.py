"""What the table is told and what it does, against the simulator in virtual time:

- a rate step with its own acceleration (`rate: {axis: outer, rate_dps: 6, accel_dps2: 2}`):
  the controller is told the ramp's limit (`:Limit 1,R,500,2`) before the demand, and the ramp
  seen in the table's telemetry takes 3 s;
- an axis with position limits (middle +-90 deg): a rate step whose worst case could pass them
  is refused when the plan is checked, with the computed excursion in the message; one that fits
  runs, and the telemetry stays inside both the limits and the plan's printed bound;
- a station beyond the table's physical envelope (5000 deg/s) is refused by `labkit check` and
  `labkit station check`, naming file, line and field.
"""
import re
import textwrap

import numpy as np
import pytest

from conftest import PROCEDURES, ROOT, commands_only, run_labkit, session_of, sim_commands
from labkit.core.station import load_station
from labkit.procedure.plan import compile_plan

pytestmark = pytest.mark.timeout(600)

LIMITED_STATION = """\
site: {name: LAB, latitude_deg: -23.2, longitude_deg: -45.9, height_m: 641}
table:
  axes:
    outer: {number: 1, max_rate_dps: 500, max_accel_dps2: 275.02}
    middle: {number: 2, max_rate_dps: 750, max_accel_dps2: 366.693,
             position_min_deg: -90, position_max_deg: 90}
    inner: {number: 3, max_rate_dps: 1000, max_accel_dps2: 859.437}
  resource: sim
imu: {port: sim}
"""


def _procedure(tmp_path, name, steps) -> str:
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"name: {name}\nsteps:\n" + textwrap.indent(textwrap.dedent(steps), "  "))
    return str(p)


@pytest.fixture(scope="module")
def ramp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ramp")
    proc = run_labkit("run", ROOT / "tests" / "procedures" / "ramp_2dps2.yaml",
                      "--out", out, "--seed", "3", "--no-calibrate", "--quiet", timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return session_of(proc)


def test_the_ramp_limit_goes_to_the_controller_before_the_demand(ramp_run):
    lines = commands_only(sim_commands(ramp_run))
    i = lines.index(":Limit 1,R,500,2")
    assert lines[i + 1] == ":Dem:Rate 1,6;:Mode:Rate 1", lines[i - 2:i + 3]
    assert ":Dem:Rate 1,6;:Mode:Rate 1" not in lines[:i]


def test_the_ramp_takes_3_s(ramp_run):
    """6 deg/s at 2 deg/s^2 is 3 s. The telemetry (10 Hz, each rate read exactly at its stamp in
    virtual time) inside 5 %..95 % of the final rate is a straight line; its slope gives the
    ramp's duration. The issue allows 3 s +- 5 %; the simulator's jerk limit (10000 deg/s^3)
    rounds the corners by 2/10000 s, far inside that."""
    from labkit.session.store import SessionStore

    tel = SessionStore.open(ramp_run).telemetry
    t, rate = tel.t_s, tel.rate_dps[:, 0]
    on = (rate > 0.05 * 6) & (rate < 0.95 * 6)
    assert on.sum() >= 20, on.sum()                     # 2.7 s of ramp at 10 Hz
    slope, _ = np.polyfit(t[on], rate[on], 1)           # deg/s^2
    ramp_s = 6.0 / slope
    assert ramp_s == pytest.approx(3.0, rel=0.05), ramp_s
    # and it stays at 6 deg/s once there
    at_speed = t > t[on][-1] + 0.2
    steady = rate[at_speed][rate[at_speed] > 5.9]
    assert len(steady) >= 10 and np.abs(steady - 6.0).max() < 1e-6


def test_a_rate_on_a_limited_axis_that_could_pass_its_limit_is_refused_at_check(tmp_path):
    st = tmp_path / "station.yaml"
    st.write_text(LIMITED_STATION)
    proc = _procedure(tmp_path, "midrate", """\
        - servo: on
        - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}
        - rate: {axis: middle, rate_dps: 10, allow_limited_axis: true}
        - wait: {duration_s: 5}
        - stop: all
        - servo: off
        """)
    p = run_labkit("check", proc, "--station", st)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    err = p.stderr.strip()
    # 10 deg/s for the rate step's worst 6.04 s (1.5 x its 0.03 s ramp + 5 s + 1 s settle) and
    # the wait's 6 s (5 s + 1 s), 0.5 s to stop and 100 / (2 x 366.7) = 0.14 deg of braking:
    # 10 x (6.04 + 6) + 5 + 0.14 = 125.5 deg
    m = re.search(rf"{re.escape(proc)}:6: steps\[3\]: the middle axis, turning at 10 deg/s since "
                  r"line 5, could reach ([\d.]+) deg during this wait in the worst case", err)
    assert m, err
    assert float(m.group(1)) == pytest.approx(125.5, abs=0.1)
    assert "beyond its limit 90 deg" in err


def test_a_rate_on_a_limited_axis_that_fits_stays_inside_the_printed_bound(tmp_path):
    st = tmp_path / "station.yaml"
    st.write_text(LIMITED_STATION)
    proc = _procedure(tmp_path, "midrate_ok", """\
        - servo: on
        - position: {outer_deg: 0, middle_deg: -20, inner_deg: 0}
        - rate: {axis: middle, rate_dps: 2, allow_limited_axis: true}
        - wait: {duration_s: 5}
        - stop: all
        - servo: off
        """)
    check = run_labkit("check", proc, "--station", st)
    assert check.returncode == 0, check.stderr
    m = re.search(r"worst-case excursion of the middle axis \(turning from line 5\): "
                  r"(-?[\d.]+) \.\. (-?[\d.]+) deg within its limits -90 \.\. 90 deg", check.stdout)
    assert m, check.stdout
    low, high = float(m.group(1)), float(m.group(2))
    plan = compile_plan(proc, load_station(str(st)))
    (exc,) = plan.excursions
    assert (round(exc.low_deg, 1), round(exc.high_deg, 1)) == (low, high)
    out = tmp_path / "out"
    run = run_labkit("run", proc, "--station", st, "--out", out, "--seed", "4",
                     "--no-calibrate", "--quiet", timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    from labkit.session.store import SessionStore

    s = SessionStore.open(session_of(run))
    mid = s.telemetry.position_deg[:, 1]
    turned = mid.max() - (-20.0)
    assert turned > 2 * 5, turned                      # it did turn: the check is not vacuous
    assert -90 <= mid.min() and mid.max() <= 90
    # 0.05 deg: the bound is printed to one decimal
    assert low - 0.05 <= mid.min() and mid.max() <= high + 0.05, (mid.min(), mid.max(), low, high)
    assert commands_only(sim_commands(session_of(run))) == plan.command_lines()


@pytest.mark.parametrize("command", ["check", "station"])
def test_a_station_beyond_the_physical_envelope_is_refused_with_file_line_and_field(
        tmp_path, command):
    st = tmp_path / "station.yaml"
    st.write_text(LIMITED_STATION.replace("outer: {number: 1, max_rate_dps: 500,",
                                          "outer: {number: 1, max_rate_dps: 5000,"))
    args = (["check", PROCEDURES / "static_133hz.yaml", "--station", st] if command == "check"
            else ["station", "check", st])
    p = run_labkit(*args)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    (line,) = p.stderr.strip().splitlines()
    said = "check" if command == "check" else "station check"       # the subcommand's words
    assert line.startswith(f"labkit {said}: error: {st}:4: table.axes.outer.max_rate_dps: "), line
    assert "5000 deg/s exceeds the 53M-2B's physical maximum of 500 deg/s" in line, line
