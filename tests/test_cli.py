"""The command line a technician types: sim, info, import, schema, station check."""
import json
import os
import signal
import struct
import subprocess
import sys

import pytest
import serial

from conftest import PROCEDURES, ROOT, run_labkit
from labkit.session.store import SessionStore


def test_sim_prints_addresses_that_real_clients_open():
    import pyvisa

    p = subprocess.Popen([sys.executable, "-m", "labkit", "sim"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        while not any("Ctrl-C" in ln for ln in lines):
            line = p.stdout.readline()
            assert line, p.stderr.read()
            lines.append(line)
        port = next(ln for ln in lines if ln.startswith("IMU")).split(": ", 1)[1].strip()
        resource = next(ln for ln in lines if ln.startswith("table")).split(": ", 1)[1].strip()
        with serial.Serial(port, 38400, timeout=2) as s:
            s.write(b"R")
            assert s.read(1) == b"H"
        rm = pyvisa.ResourceManager("@py")
        inst = rm.open_resource(resource)
        inst.write("*IDN?")
        code, length = struct.unpack("<iI", inst.read_bytes(8))   # ACL TCP framing
        reply = inst.read_bytes(length)
        inst.close()
        assert code == 0
        assert b"ACL3000" in reply
        assert resource.startswith("TCPIP0::127.0.0.1::")
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    proc = tmp_path_factory.mktemp("proc") / "short.yaml"
    proc.write_text((PROCEDURES / "static_133hz.yaml").read_text()
                    .replace("duration_s: 600", "duration_s: 60")
                    .replace("duration_s: 30", "duration_s: 5"))
    r = run_labkit("run", proc, "--out", out, "--quiet", "--no-calibrate", "--seed", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout.strip().splitlines()[-1]


def test_info_summarises_a_session(session):
    r = run_labkit("info", session)
    assert r.returncode == 0, r.stderr
    assert "completed" in r.stdout and "simulated" in r.stdout and "static" in r.stdout


def test_import_of_a_raw_capture_rebuilds_the_samples(session, tmp_path):
    raw, n = b"".join(SessionStore.iter_raw(session)), len(SessionStore.open(session).imu)
    cap = tmp_path / "capture.bin"
    cap.write_bytes(raw)
    r = run_labkit("import", cap, "--rate-hz", "133", "--mode", "continuous",
                   "--table-position", "0,0,0", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    s = SessionStore.open(r.stdout.strip().splitlines()[-1])
    assert len(s.imu) == n and [g.kind for g in s.segments] == ["static"]


def test_import_rejects_a_bad_triplet(tmp_path):
    cap = tmp_path / "c.bin"
    cap.write_bytes(b"\x00" * 10)
    r = run_labkit("import", cap, "--rate-hz", "133", "--table-position", "0,0")
    assert r.returncode == 2 and "three comma-separated numbers" in r.stderr


def test_schema_is_json_and_names_the_steps(tmp_path):
    out = tmp_path / "procedure.schema.json"
    r = run_labkit("schema", "-o", out)
    assert r.returncode == 0, r.stderr
    text = json.dumps(json.loads(out.read_text()))
    for step in ("servo", "position", "rate", "record", "warmup", "check"):
        assert step in text


def test_station_check_of_the_built_in_station():
    r = run_labkit("station", "check")
    assert r.returncode == 0, r.stderr
    assert "LABSIM" in r.stdout and "simulator" in r.stdout


def test_check_prints_the_plan_with_commands():
    r = run_labkit("check", PROCEDURES / "yaw_rate_6dps.yaml")
    assert r.returncode == 0, r.stderr
    assert ":Dem:Rate 1,6" in r.stdout
    assert "total expected duration" in r.stdout


def test_station_check_identifies_real_instruments_by_address(tmp_path):
    from labkit.sim.serve import SimConfig, start_in_process

    with start_in_process(SimConfig(speed=1.0, seed=4, imu_serial=4242)) as h:
        st = tmp_path / "lab.yaml"
        st.write_text(f"base: builtin\nimu: {{port: {h.imu_port}, expected_serial: 4242}}\n"
                      f"table: {{resource: '{h.table_resource}'}}\n")
        r = run_labkit("station", "check", st)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "serial 4242" in r.stdout and "ACL3000" in r.stdout
        # both simulators say what they are over their links, in the real protocols' identity
        assert r.stdout.count(": a labkit simulator (sessions recorded through it are marked "
                              "simulated)") == 2, r.stdout

        st.write_text(f"base: builtin\nimu: {{port: {h.imu_port}, expected_serial: 1}}\n")
        r = run_labkit("station", "check", st)
        assert r.returncode == 1 and "MISMATCH" in r.stdout


def test_station_check_names_an_unreachable_port(tmp_path):
    st = tmp_path / "lab.yaml"
    st.write_text("base: builtin\nimu: {port: /dev/ttyLABKIT_NONE}\n")
    r = run_labkit("station", "check", st)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "/dev/ttyLABKIT_NONE" in r.stdout and "not identified" in r.stdout
