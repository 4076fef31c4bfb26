"""The GPS at the command line: `labkit sim` serves a receiver, `labkit station check` identifies
one, and the station's gps: section is checked like the rest (file:line:field)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
import serial

from conftest import ROOT, run_labkit
from labkit.core.clock import SimClock
from labkit.core.errors import ConfigError
from labkit.core.station import default_station, load_station_text
from labkit.sim.gps import GpsSimulator
from labkit.sim.world import World


def test_sim_serves_a_gps_receiver():
    p = subprocess.Popen([sys.executable, "-m", "labkit", "sim"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        while not any("Ctrl-C" in ln for ln in lines):
            line = p.stdout.readline()
            assert line, p.stderr.read()
            lines.append(line)
        path = next(ln for ln in lines if ln.startswith("GPS")).split(": ", 1)[1].strip()
        with serial.Serial(path, 9600, timeout=5) as s:
            assert s.readline().startswith(b"$PASHR,POS,")
            s.write(b"$PASHS,NME,ALL,A,OFF\r\n")
            while (reply := s.readline()).startswith(b"$PASHR,POS"):
                pass                           # lines already on their way
            assert reply == b"$PASHR,ACK*3D\r\n"
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err


def test_sim_scenario_serves_the_cars_imu_and_receiver_without_a_table():
    p = subprocess.Popen([sys.executable, "-m", "labkit", "sim", "--scenario", "thesis-route"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        while not any("Ctrl-C" in ln for ln in lines):
            line = p.stdout.readline()
            assert line, p.stderr.read()
            lines.append(line)
        assert not any(ln.startswith("table simulator") for ln in lines)
        assert any(ln.startswith("drive thesis-route:") and "parked the first 180 s" in ln
                   for ln in lines)
        path = next(ln for ln in lines if ln.startswith("GPS")).split(": ", 1)[1].strip()
        with serial.Serial(path, 9600, timeout=5) as s:
            # the scenario's start, 2006-11-20 14:31:00 UTC, near INPE (23 12.39' S)
            line = s.readline()
            assert line.startswith(b"$PASHR,POS,0,") and b",2312.3" in line, line
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err


def test_sim_bad_scenario_is_one_line():
    r = run_labkit("sim", "--scenario", "nowhere")
    assert r.returncode == 2 and "nowhere" in r.stderr and "Traceback" not in r.stderr


def test_station_check_identifies_the_receiver(tmp_path):
    world = World(clock=SimClock(speed=1.0))
    with GpsSimulator(world, messages=("POS",), period_s=0.5) as sim:
        st = tmp_path / "car.yaml"
        st.write_text(f"base: builtin\ngps:\n  port: {sim.path}\n  kind: ashtech\n")
        r = run_labkit("station", "check", st)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (f"GPS (ashtech) on {sim.path}: UZ12, firmware 'ZX02': a labkit simulator (sessions "
            "recorded through it are marked simulated)") in r.stdout
    assert "GPS: ashtech on port" in r.stdout and "lever arm IMU -> antenna" in r.stdout


def test_station_check_says_when_no_receiver_answers(tmp_path):
    st = tmp_path / "car.yaml"
    st.write_text("base: builtin\ngps:\n  port: /dev/labkit-no-such-port\n  kind: nmea\n")
    r = run_labkit("station", "check", st)
    assert r.returncode == 1 and "GPS (nmea) on /dev/labkit-no-such-port: not identified" in r.stdout


def test_gps_section_defaults_and_absence():
    assert default_station().gps is None and not default_station().has_gps
    st = load_station_text("gps:\n  kind: nmea\n")
    g = st.gps
    assert st.is_simulated_gps and g.baudrate == 9600 and (g.bytesize, g.parity, g.stopbits) == \
        (8, "N", 1)
    assert g.effective_messages() == ["GGA", "GSA", "RMC"] and g.period_s == 0.5
    assert load_station_text("gps: {}\n").gps.effective_messages() == ["POS"]
    # the snapshot a session keeps loads back the same
    again = load_station_text(st.snapshot_yaml())
    assert again.gps == st.gps


@pytest.mark.parametrize("body, line, where", [
    ("gps:\n  kind: ashtech\n  period_s: 0.75\n", 3, "gps.period_s"),
    ("gps:\n  kind: nmea\n  messages: [GGA, POS]\n", 3, "gps.messages"),
    ("gps:\n  lever_arm_m: [0.1, 0.2]\n", 2, "gps.lever_arm_m"),
    ("gps:\n  port: sim\n  vertical_velocity_unit: cm/s\n", 3, "gps.vertical_velocity_unit"),
    ("gps:\n  receiver_port: E\n", 2, "gps.receiver_port"),
    ("gps:\n  baud: 9600\n", 2, "gps.baud"),
])
def test_gps_section_errors_name_file_line_field(body, line, where):
    with pytest.raises(ConfigError) as e:
        load_station_text("site:\n  name: car\n" + body, "car.yaml")
    assert e.value.file == "car.yaml" and e.value.line == line + 2 and e.value.field == where


def test_simulator_child_process_serves_the_gps_too():
    from labkit.sim.serve import SimConfig, start_subprocess

    cfg = SimConfig(speed=4.0, gps={"messages": ["POS"], "period_s": 0.5,
                                    "start_utc": "2006-11-20T14:31:00Z", "clock_offset_s": 0.0})
    with start_subprocess(cfg) as h:
        assert h.gps_port and h.gps_port.startswith("/dev/pts/")
        with serial.Serial(h.gps_port, 9600, timeout=5) as s:
            line = s.readline()
    assert line.startswith(b"$PASHR,POS,0,08,1431")      # 14:31:xx on the configured day
