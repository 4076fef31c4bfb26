"""Bad input to `labkit run`: one clear line naming file, line and field; nothing reaches an instrument."""
import textwrap

import pytest

from conftest import PROCEDURES, commands_since, run_labkit
from labkit.sim.serve import SimConfig, start_in_process

GOOD = (PROCEDURES / "static_133hz.yaml").read_text()


@pytest.fixture(scope="module")
def bench():
    """Simulators reached by address, exactly as real instruments are."""
    with start_in_process(SimConfig(speed=1.0, seed=1)) as h:
        yield h


BAD_PROCEDURES = {
    "unknown_step": ("steps:\n  - servo: on\n  - spin: {outer_deg: 3}\n", 3, "spin"),
    "rate_out_of_envelope": (
        "steps:\n  - servo: on\n  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}\n"
        "  - rate: {axis: outer, rate_dps: 900}\n", 4, "rate_dps"),
    "wrong_type": ("steps:\n  - servo: on\n  - wait: {duration_s: soon}\n", 3, "duration_s"),
    "nan": ("steps:\n  - servo: on\n  - wait: {duration_s: .nan}\n", 3, "duration_s"),
    # PyYAML notices the unclosed brace where the stream ends, one line below it.
    "yaml_syntax": ("steps:\n  - servo: on\n  - wait: {duration_s: 3\n", 4, "YAML"),
    "record_before_imu": (
        "steps:\n  - servo: on\n  - position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}\n"
        "  - record: {duration_s: 10, label: x}\n", 4, "record"),
}


@pytest.mark.parametrize("case", sorted(BAD_PROCEDURES))
def test_bad_procedure_is_rejected_before_any_byte(tmp_path, bench, case):
    text, line, field = BAD_PROCEDURES[case]
    proc_file = tmp_path / f"{case}.yaml"
    proc_file.write_text("name: bad\n" + text)
    sent_table = len(bench_table_log(bench))
    sent_imu = bench_imu_bytes(bench)
    r = run_labkit("run", proc_file, "--imu", bench.imu_port, "--table", bench.table_resource,
                   "--out", tmp_path / "out", timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert f"{proc_file}:{line + 1}" in err, err   # +1: the name line we prepended
    assert field in err
    assert commands_since(bench.table_sim, sent_table) == []
    assert bench_imu_bytes(bench) == sent_imu
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("*.h5"))


def bench_table_log(h):
    return list(h.table_sim.command_log)


def bench_imu_bytes(h):
    return h.imu_sim.bytes_received


def test_bad_station_is_rejected_before_any_byte(tmp_path, bench):
    st = tmp_path / "station.yaml"
    st.write_text(textwrap.dedent("""\
        site: {name: LAB}
        table:
          axes:
            outer: {number: 1, max_rate_dps: fast, max_accel_dps2: 100}
        """))
    sent, sent_imu = len(bench_table_log(bench)), bench_imu_bytes(bench)
    r = run_labkit("run", PROCEDURES / "static_133hz.yaml", "--station", st, "--imu",
                   bench.imu_port, "--table", bench.table_resource, "--out", tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{st}:4" in r.stderr and "max_rate_dps" in r.stderr
    assert commands_since(bench.table_sim, sent) == [] and bench_imu_bytes(bench) == sent_imu


def test_speed_refused_with_a_real_instrument(tmp_path, bench):
    r = run_labkit("run", PROCEDURES / "static_133hz.yaml", "--imu", bench.imu_port,
                   "--table", bench.table_resource, "--speed", "10", "--out", tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "speed" in r.stderr and "real" in r.stderr


def test_missing_procedure_file(tmp_path):
    r = run_labkit("run", tmp_path / "nope.yaml", "--out", tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "nope.yaml" in r.stderr


def test_missing_imu_port_is_a_clear_error_and_nothing_moves(tmp_path, bench):
    sent = len(bench_table_log(bench))
    r = run_labkit("run", PROCEDURES / "static_133hz.yaml", "--imu", "/dev/ttyLABKIT_NONE",
                   "--table", bench.table_resource, "--out", tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "/dev/ttyLABKIT_NONE" in r.stderr
    motion = [c for _, c in bench_table_log(bench)[sent:]
              if any(k in c.lower() for k in (":dem", ":mode:pos", ":mode:rate", ":int:close"))]
    assert motion == []
